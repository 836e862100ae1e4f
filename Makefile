# mpskills: two commands on a fresh machine -- `make train` and `make test`.
PY      ?= python3
VENV    := .venv
BIN     := $(VENV)/bin
STAMP   := $(VENV)/.installed
# Offscreen rendering (videos in TensorBoard, notebook frames) uses OSMesa on machines without a display:
# install libosmesa6 when we can (root with apt), and only ask MuJoCo for it when the library is there.
HAVE_OSMESA = ldconfig -p | grep -q libOSMesa
WITH_GL     = if [ -z "$${MUJOCO_GL:-}" ] && $(HAVE_OSMESA); then export MUJOCO_GL=osmesa; fi;

.PHONY: venv osmesa test train bench report clean

venv: $(STAMP) osmesa

osmesa:
	@$(HAVE_OSMESA) || { [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null \
	  && (apt-get update -qq && apt-get install -y -qq libosmesa6) >/dev/null 2>&1; } \
	  || echo "note: libosmesa6 is not installed; offscreen videos will be skipped with a warning"

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q torch==2.13.0
	$(BIN)/pip install -q -e '.[dev,distributed]'
	touch $(STAMP)

test: venv
	@$(WITH_GL) $(BIN)/python -m pytest -q

train: venv
	@logdir=runs/tball/$$(date +%Y%m%d-%H%M%S)-$$$$; \
	echo "== T-ball on arm7: imitation of the shipped swing, then eNAC (train/tball.py, default budget)"; \
	echo "   TensorBoard logs and checkpoints: $$logdir"; \
	echo "   watch them with:  $(BIN)/tensorboard --logdir runs"; \
	$(WITH_GL) $(BIN)/python train/tball.py --logdir $$logdir

# every benchmark, with the arguments its committed result file was written with (see its "command")
BENCHMARKS = "dmp.py --threads 1" "robots.py" "robots.py --dtype float32" "sim.py" \
             "learning.py --tasks reach --seeds 5 --grid-seeds 2" "learning.py --tasks via_point --seeds 5 --grid-seeds 2" \
             "learning.py --combine" "defaults.py" "step_defaults.py" "ball_in_cup_anatomy.py ball_in_cup_power ball_in_cup_reps" \
             "ball_in_cup_demo_distance.py"

bench: venv
	$(BIN)/pip install -q -e '.[bench]'
	@$(WITH_GL) for b in $(BENCHMARKS); do echo "== benchmarks/$$b"; $(BIN)/python benchmarks/$$b --json || exit 1; done

# the docs' tables and the README's results table, regenerated from benchmarks/results/*.json
report: venv
	$(BIN)/python benchmarks/report.py

clean:
	rm -rf $(VENV) runs .pytest_cache
