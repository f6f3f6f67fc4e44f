# Every target bootstraps itself: a missing .venv is created with Python 3.12 and the package is
# installed once; the install is redone only when pyproject.toml changes.
SHELL := /bin/bash
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
# python3.12 on PATH, or a pyenv-installed 3.12 whose shim is not active.
PYTHON312 ?= $(shell for p in python3.12 $$HOME/.pyenv/versions/3.12*/bin/python3.12 /usr/local/bin/python3.12 /usr/bin/python3.12; do \
	$$p -c 'import sys; assert sys.version_info[:2] == (3, 12)' >/dev/null 2>&1 && { echo $$p; break; }; done)
export HF_HUB_OFFLINE ?= 1
export MUJOCO_GL ?= egl
export TOKENIZERS_PARALLELISM ?= false

.PHONY: setup lint format test bench bench-gpu demo demo-long demo-gpu baseline demo-metaworld \
	baseline-metaworld demo-metaworld-gpu clean-venv

$(STAMP): pyproject.toml requirements/libero-nodeps.txt
	@# ffmpeg lets torchcodec (LeRobot's video decoder) load; without it every process prints a traceback.
	@command -v ffmpeg >/dev/null 2>&1 || { if [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null; then \
		echo "installing ffmpeg (apt)"; { apt-get update -qq && apt-get install -y -qq ffmpeg >/dev/null; } || echo "ffmpeg install failed: LeRobot falls back to pyav"; \
		else echo "ffmpeg not found: install it (apt install ffmpeg) so torchcodec can decode videos"; fi; }
	@test -x $(PY) || { test -n "$(PYTHON312)" || { echo "Python 3.12 not found: install it or pass PYTHON312=/path/to/python3.12"; exit 1; }; \
		echo "creating $(VENV) with $(PYTHON312)"; $(PYTHON312) -m venv $(VENV); }
	$(PY) -m pip install --no-cache-dir --upgrade --quiet pip
	$(PY) -m pip install --no-cache-dir --progress-bar off -e ".[dev]"
	$(PY) -m pip install --no-cache-dir --progress-bar off --no-deps -r requirements/libero-nodeps.txt
	@touch $(STAMP)

setup: $(STAMP)

# LeRobot's ruff settings (pyproject.toml): lint and format check, as CI runs them
lint: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .

format: $(STAMP)
	$(VENV)/bin/ruff check --fix .
	$(VENV)/bin/ruff format .

# the suite in TEST_WORKERS processes (pytest-xdist), each test file whole in one of them (module fixtures
# are built once), then the 25 slowest tests; TEST_WORKERS=1 runs it in this process
TEST_WORKERS ?= 2
test: $(STAMP)
	$(PY) -m pytest -q --durations=25 $(if $(filter 1,$(TEST_WORKERS)),,-n $(TEST_WORKERS) --dist=loadfile)

demo: $(STAMP)
	$(VENV)/bin/gstvla-demo --output_dir=outputs/demo

baseline: $(STAMP)
	$(VENV)/bin/gstvla-demo --output_dir=outputs/demo --baseline=true

# the longer profile: twice the demonstrations and twice the optimizer steps of `make demo`, so about twice
# its recording and training time (docs/experiments.md, demo_h: 25 % overall, where 192 episodes at 2400
# steps gave 17.5 %; its wall time with the others' in docs/speed.md §6)
demo-long: $(STAMP)
	$(VENV)/bin/gstvla-demo --output_dir=outputs/demo_long192 --episodes=192 --steps='[1200,2400,1200]'

# the demo on one CUDA device (unmeasured: no GPU has run it yet): the same recording (made on the CPU;
# outputs/demo_gpu/data can be copied from a CPU machine and is reused), 4x the batch and 3.3x the steps,
# 50 evaluation episodes per task on seeds no CPU run chose a lever on
demo-gpu: $(STAMP)
	$(VENV)/bin/gstvla-demo --output_dir=outputs/demo_gpu --batch_size=64 --steps='[2000,4000,2000]' \
		--num_workers=4 --eval_episodes=50 --eval_batch_size=10 --eval_seed=700000

# Meta-World (LeRobot's env with corner2's depth): MT10, 15 demonstrations per task from Meta-World's own
# scripted policies, the tiny preset's three stages, 10 evaluation episodes per task (docs/experiments.md)
demo-metaworld: $(STAMP)
	$(VENV)/bin/gstvla-demo --suite=metaworld --output_dir=outputs/demo_metaworld

# the same with LeRobot's ACT and Diffusion Policy (RGB + state) and GST-VLA without depth
baseline-metaworld: $(STAMP)
	$(VENV)/bin/gstvla-demo --suite=metaworld --output_dir=outputs/demo_metaworld --baseline=true

# Meta-World on one CUDA device (unmeasured): the 50 tasks with 50 demonstrations each as in
# lerobot/metaworld_mt50, rendered as LeRobot's env renders them, the paper preset (SigLIP and Qwen2.5
# from the Hub: a machine that reaches it), the paper's batch and 4x the tiny steps
demo-metaworld-gpu: $(STAMP)
	$(VENV)/bin/gstvla-demo --suite=metaworld --output_dir=outputs/demo_metaworld_gpu \
		--tasks=easy,medium,hard,very_hard --episodes=2500 --heldout_episodes=50 --render_profile=lerobot \
		--image_size=224 --preset=paper --batch_size=32 --steps='[2400,4800,2400]' --num_workers=4 \
		--eval_batch_size=10

bench: $(STAMP)
	$(PY) -m lerobot_gstvla.bench --out outputs/bench.json

# the paper preset in bf16 on one CUDA device (random weights, no downloads; a few minutes)
bench-gpu: $(STAMP)
	$(PY) -m lerobot_gstvla.bench.gpu --out outputs/bench_gpu.json

clean-venv:
	rm -rf $(VENV)
