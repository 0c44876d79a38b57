"""The verbs' output: human text on stdout, warnings on stderr, or one JSON document."""

import json
import sys


class Console:
    """Human output on stdout, warnings on stderr, or one JSON document with --json."""

    def __init__(self, args):
        self.json = getattr(args, "json", False)
        self.quiet = getattr(args, "quiet", False) or self.json

    def info(self, text):
        if not self.quiet:
            print(text, flush=True)

    def warn(self, text):
        print(f"neuralmls: warning: {text}", file=sys.stderr, flush=True)

    def result(self, payload, text=None):
        if self.json:
            print(json.dumps(payload, indent=2, default=str))
        elif text is not None and not self.quiet:
            print(text)
