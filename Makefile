# mpskills: two commands on a fresh machine -- `make train` and `make test`.
PY      ?= python3
VENV    := .venv
BIN     := $(VENV)/bin
STAMP   := $(VENV)/.installed
export MUJOCO_GL ?= osmesa

.PHONY: venv test train bench clean

venv: $(STAMP)

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q torch==2.13.0
	$(BIN)/pip install -q -e '.[dev,distributed]'
	touch $(STAMP)

test: venv
	$(BIN)/python -m pytest -q

train: venv
	@logdir=runs/tball/$$(date +%Y%m%d-%H%M%S); \
	echo "== T-ball on arm7: imitation of the shipped swing, then eNAC (train/tball.py, default budget)"; \
	echo "   TensorBoard logs and checkpoints: $$logdir"; \
	echo "   watch them with:  $(BIN)/tensorboard --logdir runs"; \
	$(BIN)/python train/tball.py --logdir $$logdir

bench: venv
	$(BIN)/pip install -q -e '.[bench]'
	@for b in benchmarks/*.py; do echo "== $$b"; $(BIN)/python $$b --json || exit 1; done

clean:
	rm -rf $(VENV) runs .pytest_cache
