# Two commands on a fresh machine: `make demo` and `make test`.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
OUT ?= out/demo

.PHONY: demo demo-distributed test install install-test clean check models browser

$(BIN)/python:
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip

# Every install takes the exact versions of constraints.txt (the build environment, pinned).
PIP_INSTALL := $(BIN)/pip install -q -c constraints.txt

# Stamp files so that a re-run does not reinstall unless pyproject.toml or constraints.txt changed.
$(VENV)/.installed: pyproject.toml constraints.txt | $(BIN)/python
	$(PIP_INSTALL) -e .
	touch $@

$(VENV)/.installed-test: pyproject.toml constraints.txt | $(BIN)/python
	$(PIP_INSTALL) -e ".[test]"
	touch $@ $(VENV)/.installed

install: $(VENV)/.installed
install-test: $(VENV)/.installed-test

# Rerun 0.41 ignores RERUN_ANALYTICS; `rerun analytics disable` (with CI set so
# that this very call reports nothing) is what turns its usage statistics off.
NO_ANALYTICS := CI=1 $(BIN)/rerun analytics disable >/dev/null 2>&1 || true

# `make demo WATCH=1`: the rerun node also serves the web viewer and the robot
# drives at the wall clock's pace, to be watched live in a browser.
WATCH ?=
WATCH_SET := $(if $(WATCH),--set rerun.serve=true --set sim.realtime=true)

demo: install
	@$(NO_ANALYTICS)
	@echo "$(if $(WATCH),watch it live: open the address the rerun node prints ('watch live in a browser'),to watch it live in a browser: make demo WATCH=1)"
	$(BIN)/irmap launch deploy/demo.yaml --out $(OUT) $(WATCH_SET)
	@echo "watch the recording: $(BIN)/rerun $(OUT)/session.rrd (add --web-viewer for a browser)"

# The demo over three hosts (network namespaces of this machine: root needed), every link TLS
# with mutual authentication (docs/distributed.md); the base host's summary line, as make demo's.
DIST_OUT ?= out/demo-distributed
demo-distributed: install
	@$(NO_ANALYTICS)
	$(BIN)/python -m irmap.deploy.netns $(if $(filter out/demo,$(OUT)),$(DIST_OUT),$(OUT))

check: install
	$(BIN)/irmap check deploy/demo.yaml

# The browser test (tests/browser/) drives Debian's chromium with playwright-core
# from npm, both installed here: chromium only when /usr/bin/chromium is missing.
BROWSER := tests/browser
CHROMIUM := /usr/bin/chromium
SUDO := $(shell [ "$$(id -u)" = 0 ] || echo sudo)

$(CHROMIUM):
	$(SUDO) apt-get update
	$(SUDO) env DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends chromium

$(BROWSER)/node_modules/.installed: $(BROWSER)/package.json $(BROWSER)/package-lock.json
	cd $(BROWSER) && npm ci --no-audit --no-fund
	touch $@

browser: $(CHROMIUM) $(BROWSER)/node_modules/.installed

# Two workers (pytest-xdist), each test file whole on one of them: the sessions of a file share its
# module fixtures, and most tests wait on simulated or wall-clock time more than they compute.
TEST_WORKERS ?= 2
test: install-test browser
	@$(NO_ANALYTICS)
	$(BIN)/python -m pytest -q -n $(TEST_WORKERS) --dist loadfile

# Rebuild the shipped learned models from scratch (datasets in out/models/,
# models in learners_onnx/models/); deterministic: same bytes every time.
# The paper's protocol (nb dt ada nn): its features, its one training square.
# Ours (*_plus): sensor-relative "beams" features (naive Bayes: "beam1", the
# nearest beam only, as its inputs must be near-independent), the square and six
# generated arenas. Each model is then tuned (`irmap tune`: gain and dead zone of its
# inverse sensor model) on the arenas it was trained in, never on the test arena; ada_plus and
# nb_plus on 600 s drives of all seven, for the best sum among the settings whose "all" rises with length.
# Last, the map stage refined_plus (`irmap train-stage`): a learned model over nn_plus's
# and classic's maps, trained on maps of the square and 24 generated arenas (learners_onnx/stage.py), its
# threshold chosen for the largest lead over classic in both columns at every length (--objective lead).
# Then refined_halves: the same recipe over nn_plus's, classic's and the classic model's evidence in two
# halves (classic_hits, classic_free: where beams ended, where they crossed), on drives of its own, of the
# square and 49 generated arenas (its held-out "occupied" still rose from 20 to 40 fitted arenas; docs/results.md),
# its threshold chosen for issue #13's goals: the largest smallest margin of the leads over classic and of all and
# occupied at 300 s above 0.98 and 0.97 (--objective goal), and with it where the stage leaves a cell that classic
# did not observe unobserved (--anchors classic: below |log-odds| 4, the level the held-out arenas could tell from
# no cost arena-wide; learners_onnx/stages/README.md).
IRMAP := $(BIN)/irmap
# ada_plus and nb_plus: tuned so that "all" does not fall with the drive's length on their training arenas
# (their maps' "all" fell on unseen arenas when tuned for the sum at the end of 60 s drives; docs/results.md).
TUNE_RISING := --data out/models/tune_plus_long.npz --lengths 60 120 300 600 --objective rising
# nb_plus's gain is searched from 0.00625 to 0.1 (the default grid: 0.05 to 0.3): at 0.05 most of its cells sit at the
# grid's clamp after 60 s, and its map weighs fewer of the passes over a cell (docs/results.md, "Arenas 80 to 89").
NB_PLUS_GAINS := --gains 0.00625 0.0125 0.025 0.05 0.1
SQUARE := deploy/worlds/train_square.yaml
NN_PLUS_ARGS ?=

models: install-test
	mkdir -p out/models
	$(IRMAP) dataset --world $(SQUARE) --duration 240 --every 4 --seed 0 --quiet --out out/models/paper.npz
	$(IRMAP) dataset --world $(SQUARE) --duration 120 --every 1 --seed 0 --quiet --out out/models/tune_paper.npz
	$(IRMAP) dataset --world $(SQUARE) --random-worlds 6 --duration 120 --every 6 --seed 0 --quiet --out out/models/plus.npz
	$(IRMAP) dataset --world $(SQUARE) --random-worlds 3 --duration 60 --every 1 --seed 0 --quiet --out out/models/tune_plus.npz
	$(IRMAP) dataset --world $(SQUARE) --random-worlds 6 --duration 600 --every 1 --seed 0 --quiet --out out/models/tune_plus_long.npz
	for l in nb dt ada nn; do \
	  $(IRMAP) train --learner $$l --data out/models/paper.npz --features paper --seed 0 --quiet --out learners_onnx/models/$$l.onnx && \
	  $(IRMAP) tune --model learners_onnx/models/$$l.onnx --data out/models/tune_paper.npz --quiet || exit 1; \
	done
	for l in nb dt ada nn; do \
	  $(IRMAP) train --learner $$l --data out/models/plus.npz --features $$([ $$l = nb ] && echo beam1 || echo beams) \
	    --seed 0 --name $${l}_plus \
	    $$([ $$l = nn ] && echo "$(NN_PLUS_ARGS)") --quiet --out learners_onnx/models/$${l}_plus.onnx && \
	  $(IRMAP) tune --model learners_onnx/models/$${l}_plus.onnx $$(case $$l in nb) echo "$(TUNE_RISING) $(NB_PLUS_GAINS)";; \
	    ada) echo "$(TUNE_RISING)";; *) echo "--data out/models/tune_plus.npz";; esac) --quiet || exit 1; \
	done
	$(IRMAP) train-stage --name refined_plus --inputs nn_plus classic --world $(SQUARE) --random-worlds 24 --seed 0 \
	  --lengths 60 120 300 --runs out/models/stage --quiet --out learners_onnx/stages/refined_plus.onnx
	$(IRMAP) train-stage --name refined_halves --inputs nn_plus classic classic_hits classic_free --world $(SQUARE) \
	  --random-worlds 49 --seed 0 --lengths 60 120 300 --runs out/models/stage_split --objective goal --anchors classic --quiet \
	  --out learners_onnx/stages/refined_halves.onnx

clean:
	rm -rf $(VENV) out .pytest_cache
