# The README quick start: `make demo` runs the main job, `make test` runs the test suite.
# Both create .venv and install what they need (idempotent: a stamp file tracks the install).
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
# what `make demo` and `make test` use: the tests cover --runtime onnx, the NAVSIM reader and training
EXTRAS := test,onnx,navsim,train
STAMP := $(VENV)/.installed-$(shell cat pyproject.toml constraints.txt | sha1sum | cut -c1-12)

.PHONY: demo test lint install clean checkpoint refresh-replay baselines test-data score-heads dagger-mimir \
	dagger-diffusiondrive round2

$(STAMP): pyproject.toml constraints.txt
	@test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q torch==2.13.0
	$(BIN)/python -m pip install -q -e '.[$(EXTRAS)]'
	@rm -f $(VENV)/.installed-*; touch $(STAMP)

install: $(STAMP)

demo: $(STAMP)
	$(BIN)/mimir demo

test: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/python -m pytest

lint: $(STAMP)
	$(BIN)/ruff check . && $(BIN)/ruff format --check .

clean:
	rm -rf $(VENV) runs .pytest_cache

# Reproduce the shipped tiny checkpoint (seed 0): dataset of ~25k train samples from 860 expert episodes, then
# guidance (3 epochs), then the planner (2 epochs) on that guidance's own goals, one DDIM step (1 thread each), then
# copied to checkpoints/tiny/, then one DAgger round of the planner (dagger-mimir below). It first installs the exact versions of constraints.txt (the reference environment):
# the dataset's warps (opencv) and the weights (torch, numpy, scikit-learn) depend on them.
# See docs/results.md for timings.
TRAIN_SCENARIOS := highway,merge,exit,roundabout,intersection,racetrack,two-way
checkpoint: $(STAMP)
	$(BIN)/python -m pip install -q -c constraints.txt -e '.[$(EXTRAS)]'
	$(BIN)/mimir world dataset --out data/train --split train --episodes 860 --workers 2 \
		--scenarios $(TRAIN_SCENARIOS) --overwrite
	$(BIN)/mimir checkpoint train --data data/train --out runs/train-tiny --seed 0 \
		--guidance-epochs 3 --planner-epochs 2
	$(MAKE) dagger-mimir

# One DAgger round per diffusion row (training/dagger.py, docs/results.md "DAgger"): the round-0 planner of
# runs/train-tiny drives 200 train-split episodes (its classifier picking), the expert labels every state it
# visits from a copy of the world (pdm-closed where that copy collides or leaves the road), and the planner is
# fine-tuned for 700 steps on data/train plus those states, then shipped. The score heads are trained for the
# new weights afterwards (`make score-heads`).
DAGGER_SEEDS := 51000:51200
FT_STEPS := --epochs 1 --max-steps 700 --lr 2e-4 --seed 0 --threads 1 --no-progress
FINETUNE := --out runs/dagger-tiny $(FT_STEPS)
dagger-mimir: $(STAMP)
	$(BIN)/mimir checkpoint dagger mimir --checkpoint-dir runs/train-tiny --out data/dagger-mimir \
		--seeds $(DAGGER_SEEDS) --workers 2 --overwrite --no-progress
	mkdir -p runs/dagger-tiny && cp runs/train-tiny/vocabulary.npz runs/dagger-tiny/
	$(BIN)/mimir train planner --data data/train,data/dagger-mimir $(FINETUNE) \
		--init runs/train-tiny/planner.safetensors --goals runs/train-tiny/guidance.safetensors \
		--goal-share 1 --set infer_steps=1
	cp runs/dagger-tiny/planner.safetensors checkpoints/tiny/

dagger-diffusiondrive: $(STAMP)
	$(BIN)/mimir checkpoint dagger diffusiondrive --checkpoint-dir runs/train-tiny --out data/dagger-diffusiondrive \
		--seeds $(DAGGER_SEEDS) --workers 2 --overwrite --no-progress
	mkdir -p runs/dagger-tiny && cp runs/train-tiny/vocabulary.npz runs/dagger-tiny/
	$(BIN)/mimir train baseline diffusiondrive --preset tiny --data data/train,data/dagger-diffusiondrive $(FINETUNE) \
		--init runs/train-tiny/baseline_diffusiondrive.safetensors --set infer_steps=1
	cp runs/dagger-tiny/baseline_diffusiondrive.safetensors checkpoints/tiny/

# The diffusion rows' score heads (fast_planner/score_head.py): each planner's own candidates at 4,000 expert states
# of data/train and at every state of 96 closed-loop rollouts on train seeds (its classifier driving), scored by the
# world's scorer; written beside each planner file in checkpoints/tiny/ (mimir-gauss shares mimir's planner file).
# Needs data/train and the planners (`make checkpoint`, `make baselines`); about 25 min per head on one core.
HEAD_ARGS := --data data/train --checkpoint-dir checkpoints/tiny --samples 4000 --closed-seeds 50000:50096 --workers 1
score-heads: $(STAMP)
	$(BIN)/mimir checkpoint score-head mimir $(HEAD_ARGS)
	$(BIN)/mimir checkpoint score-head diffusiondrive $(HEAD_ARGS)
	$(BIN)/mimir checkpoint score-head goalflow $(HEAD_ARGS)

# The second round that ships (docs/results.md, "A drift round"), for both diffusion rows alike: each rolls out its
# round-1 files with its head on 200 train episodes as it drives (data/dagger2-*), and on 200 more with drift events
# (the executed plan turned 1-4 degrees, 1-3 frames at a time, 10% of frames; data/drift-*), the expert labelling
# every visited state; both are then fine-tuned from round 1 on data/train plus all four sets (700 steps, lr 2e-4)
# and shipped, and their heads retrained. Needs the round-1 files and heads in checkpoints/tiny/ (`make checkpoint`,
# `make baselines`, `make score-heads`); keeps a copy of them in runs/round1-tiny/. About 85 min on 2 cores here, summed
# from its steps timed one by one (not yet run end to end).
ROUND2_DATA := data/train,data/dagger2-mimir,data/dagger2-diffusiondrive,data/drift-mimir,data/drift-diffusiondrive
ROUND1 := runs/round1-tiny
DRIFT := --drift 1:4 --drift-rate 0.1
# $(call ROLLOUT,ROW,OUT,SEEDS[,OPTIONS]): ROW's round-1 files drive with its head, the expert labels the states
ROLLOUT = $(BIN)/mimir checkpoint dagger $(1)@head=1 --checkpoint-dir $(ROUND1) --out $(2) --seeds $(3) $(4) \
	--workers 2 --overwrite --no-progress
round2: $(STAMP)
	rm -rf $(ROUND1) && cp -r checkpoints/tiny $(ROUND1)
	$(call ROLLOUT,mimir,data/dagger2-mimir,52000:52200)
	$(call ROLLOUT,diffusiondrive,data/dagger2-diffusiondrive,52000:52200)
	$(call ROLLOUT,mimir,data/drift-mimir,54000:54200,$(DRIFT))
	$(call ROLLOUT,diffusiondrive,data/drift-diffusiondrive,55000:55200,$(DRIFT))
	mkdir -p runs/round2-mimir runs/round2-diffusiondrive
	cp $(ROUND1)/vocabulary.npz runs/round2-mimir/ && cp $(ROUND1)/vocabulary.npz runs/round2-diffusiondrive/
	$(BIN)/mimir train planner --data $(ROUND2_DATA) --out runs/round2-mimir $(FT_STEPS) \
		--init $(ROUND1)/planner.safetensors --goals $(ROUND1)/guidance.safetensors --goal-share 1 --set infer_steps=1
	$(BIN)/mimir train baseline diffusiondrive --preset tiny --data $(ROUND2_DATA) --out runs/round2-diffusiondrive \
		$(FT_STEPS) --init $(ROUND1)/baseline_diffusiondrive.safetensors --set infer_steps=1
	cp runs/round2-mimir/planner.safetensors runs/round2-diffusiondrive/baseline_diffusiondrive.safetensors checkpoints/tiny/
	$(BIN)/mimir checkpoint score-head mimir $(HEAD_ARGS)
	$(BIN)/mimir checkpoint score-head diffusiondrive $(HEAD_ARGS)

# Re-record the replay regression recording after the shipped checkpoint changed.
refresh-replay: $(STAMP)
	rm -rf runs/replay-refresh
	$(BIN)/mimir demo --episodes 1 --duration 6 --scenarios roundabout --pictures 0 --out runs/replay-refresh
	cp runs/replay-refresh/*/session.mcap tests/data/replay_session.mcap

# The baselines of docs/results.md (M0 DiffusionDrive, M1 GoalFlow-like, M2 Gaussian guidance, MLP, TransFuser),
# trained into runs/train-tiny/ next to the shipped M3 pair with its vocabulary, then shipped into checkpoints/tiny/.
# Every diffusion row and TransFuser get the planner's 2 epochs. Needs data/train (`make checkpoint` makes it).
BASE_ARGS := --preset tiny --data data/train --out runs/train-tiny --seed 0 --threads 1
BASELINE_FILES := baseline_diffusiondrive.safetensors baseline_goalflow.safetensors \
	baseline_mimir-gaussian.safetensors baseline_mlp.safetensors baseline_transfuser.safetensors
baselines: $(STAMP)
	mkdir -p runs/train-tiny
	for f in guidance.safetensors planner.safetensors vocabulary.npz; do cp -n checkpoints/tiny/$$f runs/train-tiny/; done
	$(BIN)/mimir train baseline diffusiondrive $(BASE_ARGS) --epochs 2 --set infer_steps=1
	$(BIN)/mimir train baseline goalflow $(BASE_ARGS) --epochs 2 --set infer_steps=1
	$(BIN)/mimir train baseline mimir-gaussian $(BASE_ARGS) --epochs 2
	$(BIN)/mimir train baseline mlp $(BASE_ARGS) --epochs 3
	$(BIN)/mimir train baseline transfuser $(BASE_ARGS) --epochs 2
	for f in $(BASELINE_FILES); do cp runs/train-tiny/$$f checkpoints/tiny/; done
	$(MAKE) dagger-diffusiondrive

# The test data of docs/results.md: data/test (64 test-split episodes) and data/test2 (seeds 200064-200191, the
# samples the targets were checked on).
test-data: $(STAMP)
	$(BIN)/mimir world dataset --out data/test --split test --episodes 64 --workers 2 --overwrite
	$(BIN)/mimir world dataset --out data/test2 --split test --seeds 200064:200192 --workers 2 --overwrite

# An interpreter with NAVSIM's pins (Python 3.9, numpy 1.23.4, opencv 4.9) plus eclipse-zenoh and msgpack, for the
# NAVSIM agent's tests (tests/test_navsim.py runs the agent harness with it when .venv39 exists, else with .venv).
# Needs a python3.9 (e.g. pyenv's) as PY39.
PY39 ?= $(or $(shell ls $(HOME)/.pyenv/versions/3.9*/bin/python 2>/dev/null | head -1),$(shell command -v python3.9))
.PHONY: navsim-env
navsim-env:
	@test -n "$(PY39)" || (echo "navsim-env: no python3.9 found; set PY39=/path/to/python3.9" >&2; exit 2)
	@test -x .venv39/bin/python || $(PY39) -m venv .venv39
	.venv39/bin/python -m pip install -q numpy==1.23.4 opencv-python-headless==4.9.0.80 pillow msgpack pyquaternion \
		'eclipse-zenoh>=1.10,<1.11'
