# make demo : create .venv (torch CPU 2.13.0 first, then every extra), run `neuralmls demo`
# make test : same set-up if needed (and .venv-blender, see below), then the whole test suite
# make blender : .venv-blender, Blender 5.0 as a module (bpy==5.0.1 needs Python 3.11 and
#               numpy<2, so never in .venv) for the tests that open our outputs in Blender
# make blender-addon : build the Blender extension dist/neuralmls_blender-<version>.zip
# make gltf-validator : the Khronos glTF-Validator (npm package gltf-validator) in .node/,
#               for the tests that validate our glTF outputs (they skip without node)
# make onnxruntime-node : onnxruntime-node in .node/, for the tests that run the portable
#               graphs (neuralmls export) in a second language (they skip without node).
#               --ignore-scripts: its install script fetches GPU binaries from a host that
#               may be unreachable; the CPU binaries ship inside the package.
# make web : the page of `neuralmls view` (web/: three.js, onnxruntime-web, esbuild pinned in
#               web/package-lock.json; `npm ci` from the npm registry), bundled into
#               neuralmls/view/static (package data). `make demo` and `make test` build it.
# make chromium : Debian's chromium (apt-get, needs root) for the browser tests of
#               `neuralmls view` (they skip, saying why, without it)
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed
PYTHON311     ?= python3.11
BLENDER_VENV  := .venv-blender
BLENDER_STAMP := $(BLENDER_VENV)/.installed
BLENDER_LOG   := .venv-blender.log
NODE_DIR      := .node
GLTF_VALIDATOR := $(NODE_DIR)/node_modules/gltf-validator/package.json
ORT_NODE      := $(NODE_DIR)/node_modules/onnxruntime-node/package.json
WEB_BUNDLE    := neuralmls/view/static/build.json
WEB_SOURCES   := web/package.json web/package-lock.json web/build.mjs $(wildcard web/src/*)

.PHONY: demo test setup blender bench clean blender-addon gltf-validator onnxruntime-node fuzz web chromium

SETUP_LOG := .venv-setup.log

# pip's and setuptools' output goes to $(SETUP_LOG); its tail is shown if a step fails.
$(STAMP): pyproject.toml
	@echo "make: setting up $(VENV) (torch==2.13.0 CPU, then the project with every extra; log: $(SETUP_LOG))"
	@{ test -x $(BIN)/python || $(PYTHON) -m venv $(VENV); } >$(SETUP_LOG) 2>&1 \
	  && $(BIN)/python -m pip install --disable-pip-version-check --upgrade pip >>$(SETUP_LOG) 2>&1 \
	  && $(BIN)/python -m pip install --disable-pip-version-check torch==2.13.0 >>$(SETUP_LOG) 2>&1 \
	  && $(BIN)/python -m pip install --disable-pip-version-check -e '.[train,preview,evaluate,batch,fast,dev,fuzz]' >>$(SETUP_LOG) 2>&1 \
	  || { tail -n 40 $(SETUP_LOG); echo "make: set-up failed (see $(SETUP_LOG))"; exit 1; }
	@echo "make: compiling the optional numba kernels once (MLS, large-file reader/writer, normal sums)"
	@$(BIN)/python -c "from neuralmls.runtime import mls_kernel, normals; from neuralmls.runtime.formats import text_io_kernel; from neuralmls.runtime.formats.obj import kernel as o; from neuralmls.runtime.formats.ply import kernel as p; from neuralmls.runtime.formats.xyz import kernel as x; mls_kernel.kernel(); normals.kernels(); [k.kernels() for k in (text_io_kernel, o, p, x)]" >>$(SETUP_LOG) 2>&1 || true
	@touch $(STAMP)

setup: $(STAMP)

# Without python3.11 (or if the install fails: see $(BLENDER_LOG)) the Blender tests skip
# and say why; pip's output goes to the log, so `make test` stays quiet.
$(BLENDER_STAMP):
	@if ! command -v $(PYTHON311) >/dev/null 2>&1; then \
	  echo "make: $(PYTHON311) not found; the Blender client tests will be skipped"; \
	elif { test -x $(BLENDER_VENV)/bin/python || $(PYTHON311) -m venv $(BLENDER_VENV); } >$(BLENDER_LOG) 2>&1 \
	    && $(BLENDER_VENV)/bin/python -m pip install --quiet --disable-pip-version-check \
	       bpy==5.0.1 'numpy<2' >>$(BLENDER_LOG) 2>&1 \
	    && $(BLENDER_VENV)/bin/python -c "import bpy" >>$(BLENDER_LOG) 2>&1; then \
	  touch $(BLENDER_STAMP); \
	else \
	  echo "make: could not install bpy into $(BLENDER_VENV) (see $(BLENDER_LOG)); the Blender client tests will be skipped"; \
	  rm -rf $(BLENDER_VENV); \
	fi

blender: $(BLENDER_STAMP)

# Without node/npm (or if the install fails) the validator tests skip and say why.
$(GLTF_VALIDATOR):
	@if ! command -v npm >/dev/null 2>&1; then \
	  echo "make: npm not found; the glTF-Validator tests will be skipped"; \
	else \
	  mkdir -p $(NODE_DIR) && npm install --silent --no-audit --no-fund --prefix $(NODE_DIR) \
	    gltf-validator@2.0.0-dev.3.10 >/dev/null 2>&1 \
	  || echo "make: could not install gltf-validator into $(NODE_DIR); the glTF-Validator tests will be skipped"; \
	fi

gltf-validator: $(GLTF_VALIDATOR)

$(ORT_NODE):
	@if ! command -v npm >/dev/null 2>&1; then \
	  echo "make: npm not found; the onnxruntime-node tests will be skipped"; \
	else \
	  mkdir -p $(NODE_DIR) && npm install --silent --no-audit --no-fund --ignore-scripts \
	    --prefix $(NODE_DIR) onnxruntime-node@1.30.0 >/dev/null 2>&1 \
	  || echo "make: could not install onnxruntime-node into $(NODE_DIR); the onnxruntime-node tests will be skipped"; \
	fi

onnxruntime-node: $(ORT_NODE)

# Without node/npm the page cannot be built: `neuralmls view` then says so, and its
# browser tests skip.
$(WEB_BUNDLE): $(WEB_SOURCES)
	@if ! command -v npm >/dev/null 2>&1; then \
	  echo "make: npm not found; the viewer page (neuralmls view) is not built"; \
	else \
	  cd web && npm ci --silent --no-audit --no-fund --ignore-scripts >/dev/null 2>&1 \
	    && node build.mjs \
	  || echo "make: could not build the viewer page (web/); neuralmls view will say so"; \
	fi

web: $(WEB_BUNDLE)

# Debian's chromium for the browser tests (Playwright, from pip, drives it; its own browser
# download is not used). Needs root; without it the tests skip.
chromium:
	@command -v chromium >/dev/null 2>&1 || { \
	  if [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then \
	    apt-get install -y chromium >/dev/null 2>&1 \
	    || echo "make: could not install chromium; the viewer's browser tests will be skipped"; \
	  else \
	    echo "make: chromium not found (apt-get install chromium, as root); the viewer's browser tests will be skipped"; \
	  fi; }

demo: $(STAMP) $(WEB_BUNDLE)
	$(BIN)/neuralmls demo

test: $(STAMP) $(BLENDER_STAMP) $(GLTF_VALIDATOR) $(ORT_NODE) $(WEB_BUNDLE) chromium
	$(BIN)/python -m pytest -q

# make fuzz : every reader's fuzz harness (fuzz/) for FUZZ_SECONDS each (default 600), at most
#             FUZZ_JOBS (default 2) at a time, each one process (FUZZ_SEGMENT=N: segments of N s)
#             sharing its corpus; seeds rebuilt into fuzz/work/ first; prints the
#             executions and coverage per harness; exit 1 on a finding (fuzz/work/findings/)
FUZZ_SECONDS ?= 600
FUZZ_JOBS    ?= 2
FUZZ_SEGMENT ?= 0
fuzz: $(STAMP)
	$(BIN)/python fuzz/run_all.py --seconds $(FUZZ_SECONDS) --jobs $(FUZZ_JOBS) --segment $(FUZZ_SEGMENT)

blender-addon: $(STAMP)
	$(BIN)/python blender_addon/build_extension.py

clean:
	rm -rf $(VENV) $(BLENDER_VENV) $(BLENDER_LOG) $(SETUP_LOG) $(NODE_DIR) neuralmls_demo build *.egg-info fuzz/work \
	  web/node_modules neuralmls/view/static
