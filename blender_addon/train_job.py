"""``neuralmls train`` in a subprocess, polled without blocking (no bpy here).

Training needs torch, which does not live inside Blender, so the add-on runs the
configured ``neuralmls`` executable and polls it from a timer: ``poll()`` returns at once
with the state, the progress (the step count from the trainer's progress bar on stderr)
and, when it ends, one line saying what happened.
"""

import os
import re
import signal
import subprocess
import threading

PROGRESS = re.compile(rb"(\d+)/(\d+) \[")  # tqdm: " 12/200 [00:01<..."
ERROR_PREFIX = "neuralmls: error: "


class TrainJob:
    """One ``neuralmls train ASSET -c CONTROL_POINTS -o OUTPUT [--steps N]`` run.

    state : "running", "done", "failed" or "cancelled"
    step, total : the trainer's progress (None until it reports)
    message : one line: the progress while running, the summary or the error at the end
    """

    def __init__(self, executable, asset, control_points, output, steps=0):
        self.command = [str(executable), "train", str(asset), "-c", str(control_points),
                        "-o", str(output)]
        if steps:
            self.command += ["--steps", str(int(steps))]
        self.output = str(output)
        self.state, self.step, self.total = "running", None, None
        self.message = "starting neuralmls train"
        self._lines, self._stdout = [], []
        self._lock = threading.Lock()
        try:
            self._proc = subprocess.Popen(self.command, stdin=subprocess.DEVNULL,
                                          stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                          start_new_session=True)
        except OSError as exc:
            self._proc = None
            self.state, self.message = "failed", f"cannot run {executable}: {exc.strerror or exc}"
            return
        self._readers = [threading.Thread(target=self._read_stderr, daemon=True),
                         threading.Thread(target=self._read_stdout, daemon=True)]
        for t in self._readers:
            t.start()

    def _read_stderr(self):
        buf = b""
        for chunk in iter(lambda: self._proc.stderr.read1(4096), b""):
            buf += chunk
            *parts, buf = re.split(rb"[\r\n]", buf)
            for part in parts:
                self._take(part)
        self._take(buf)

    def _take(self, raw):
        m = PROGRESS.search(raw)
        with self._lock:
            if m:
                self.step, self.total = int(m.group(1)), int(m.group(2))
            elif raw.strip():
                self._lines.append(raw.decode("utf-8", "replace").strip())

    def _read_stdout(self):
        for line in self._proc.stdout:
            with self._lock:
                self._stdout.append(line.decode("utf-8", "replace").strip())

    @property
    def fraction(self):
        """Progress in [0, 1], or None before the first report."""
        return None if not self.total else min(1.0, self.step / self.total)

    def poll(self):
        """Update and return ``state`` (never blocks while the process runs)."""
        if self.state != "running":
            return self.state
        rc = self._proc.poll()
        if rc is None:
            with self._lock:
                if self.total:
                    self.message = f"training: step {self.step}/{self.total}"
            return self.state
        for t in self._readers:
            t.join()
        with self._lock:
            errors = [ln for ln in self._lines if ln.startswith(ERROR_PREFIX)]
            if rc == 0:
                self.state = "done"
                if self.total:  # the bar is cleared at the end (and may stop early): complete
                    self.step = self.total
                self.message = next((ln for ln in reversed(self._stdout + self._lines)
                                     if ln.startswith("trained")), f"wrote {self.output}")
            else:
                self.state = "failed"
                last = errors[-1] if errors else (self._lines or [f"exit code {rc}"])[-1]
                self.message = last[:300]
        return self.state

    def cancel(self):
        """Stop the training (SIGTERM to its process group); nothing is written."""
        if self.state != "running":
            return
        try:
            os.killpg(self._proc.pid, signal.SIGTERM)
        except ProcessLookupError:
            pass
        try:
            self._proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            os.killpg(self._proc.pid, signal.SIGKILL)
            self._proc.wait()
        for t in self._readers:
            t.join()
        self.state, self.message = "cancelled", "training cancelled"
