# Quick start: `make demo` and `make test` on a fresh machine (each sets itself up).
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
# Ray RLlib pins gymnasium, so the rllib engine (agents/engines/rllib.py) and its tests get a venv of their own.
RLVENV := .venv-rllib
RLBIN := $(RLVENV)/bin
# A CPU wheel of torch lies on this machine's disk; elsewhere pip takes torch from PyPI.
WHEELS := $(wildcard /opt/wheels)
TORCH_PIN := $(if $(WHEELS),torch==2.13.0 --find-links $(WHEELS),torch)

.PHONY: venv venv-rllib demo test bench bench-train lint clean policies

$(BIN)/.installed: pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q $(TORCH_PIN)
	$(BIN)/pip install -q -e ".[rl,dev]"
	touch $@

venv: $(BIN)/.installed

$(RLBIN)/.installed: pyproject.toml
	$(PY) -m venv $(RLVENV)
	$(RLBIN)/pip install -q --upgrade pip
	$(RLBIN)/pip install -q $(TORCH_PIN)
	$(RLBIN)/pip install -q -e ".[rl,rllib,dev]"
	touch $@

venv-rllib: $(RLBIN)/.installed

demo: venv
	$(BIN)/auvform demo --out demo

# Every test runs in one of the two venvs: the rllib-marked ones (tests/test_rllib.py) in .venv-rllib, on the
# loopback (RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0 keeps Ray's node address 127.0.0.1), the rest in .venv.
test: venv venv-rllib
	$(BIN)/ruff check .
	$(BIN)/python -m pytest -q -n 2 -m "not rllib" tests
	RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0 RAY_USAGE_STATS_ENABLED=0 OMP_NUM_THREADS=1 \
	    $(RLBIN)/python -m pytest -q -m rllib tests/test_rllib.py

bench: venv
	$(BIN)/pip install -q -e ".[bench]"
	$(BIN)/python benchmarks/bench_core.py
	$(BIN)/python benchmarks/bench_envs.py
	$(BIN)/python benchmarks/bench_paths.py

# Training throughput: RLlib PPO with 0, 1, 2 env runners against SB3 (README: Training on Ray RLlib).
bench-train: venv-rllib
	RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0 RAY_USAGE_STATS_ENABLED=0 $(RLBIN)/python benchmarks/bench_train.py --sample-only

lint: venv
	$(BIN)/ruff check --fix . && $(BIN)/ruff format --check . || true

clean:
	rm -rf $(VENV) $(RLVENV) demo runs .pytest_cache

# Re-train the shipped policies (fixed seeds; about 50 minutes on 2 cores). See agents/policies/README.md.
# ppo and residual: observation layout 2 with the one nearest other follower (session 11, as ppo-f1).
NB1 := --obs-layout 2 --n-neighbours 1 --neighbours followers
HARD := '{"disturbance_prob": 0.5, "disturbance_max": 2500.0, "mass_change_prob": 0.3, "mass_factor_range": [1.0, 16.0]}'
policies: venv
	$(BIN)/python -m agents.train $(NB1) --total-timesteps 2500000 --seed 0 --out runs/ppoR5 --n-epochs 10 \
	    --reward-scale 0.01 --log-std-init -0.5 --gamma 0.97 --action-repeat 5 --n-steps 128 --batch-size 2048 \
	    --eval-every 100000
	$(BIN)/python -m agents.train $(NB1) --total-timesteps 1000000 --seed 0 --out runs/ppoFT1 --n-epochs 10 \
	    --reward-scale 0.01 --gamma 0.97 --action-repeat 5 --n-steps 128 --batch-size 4096 --eval-every 100000 \
	    --init-from runs/ppoR5 --reset-log-std --learning-rate 1e-4 --log-std-init -1.6
	$(BIN)/python -m agents.train $(NB1) --total-timesteps 1500000 --seed 1 --out runs/ppoFT3 --n-epochs 10 \
	    --reward-scale 0.01 --gamma 0.97 --action-repeat 5 --n-steps 256 --batch-size 8192 --eval-every 150000 \
	    --init-from runs/ppoFT1 --reset-log-std --learning-rate 1e-4 --log-std-init -2.0
	$(BIN)/python -m agents.train $(NB1) --residual --residual-scale 1.0 --residual-gate-m 0.3 \
	    --total-timesteps 2000000 --seed 1 --out runs/residualG --n-epochs 10 --reward-scale 0.01 \
	    --log-std-init -1.0 --gamma 0.97 --action-repeat 5 --n-steps 128 --batch-size 2048 --eval-every 200000 \
	    --random-options $(HARD)
	$(BIN)/python -m agents.train --residual --residual-scale 1.0 --residual-gate-m 0.3 --total-timesteps 2000000 \
	    --seed 0 --out runs/residual_safe --n-epochs 10 --reward-scale 0.01 --log-std-init -1.0 --gamma 0.97 \
	    --action-repeat 5 --n-steps 128 --batch-size 2048 --eval-every 200000 --safety-filter cbf \
	    --random-options $(HARD)
	PYTHON=$(BIN)/python agents/recipes/ppo_f1.sh 0 runs/ppo_f1_s0
	PYTHON=$(BIN)/python agents/recipes/ppo_sensed.sh 0 runs/ppo_sensed_s0
	cp runs/ppoFT3/policy.npz agents/policies/ppo_velocity.npz
	cp runs/residualG/policy.npz agents/policies/residual_velocity.npz
	cp runs/residual_safe/policy.npz agents/policies/residual_safe_velocity.npz
	cp runs/ppo_f1_s0/policy.npz agents/policies/ppo_f1_velocity.npz
	cp runs/ppo_sensed_s0/policy.npz agents/policies/ppo_sensed_velocity.npz
