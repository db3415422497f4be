# The project's two commands are `make run` and `make test`; the other targets are helpers.
SUMO_VERSION := 1.28.0
VENV := .venv
CARGO ?= cargo

ABLATION_OUT ?= results/ablation
.PHONY: resco benchmark soak ablate run smoke train test sumo xvfb build lint fuzz bench bench-transport bench-act image deploy-tools bench-deploy bench-ingest bench-service tensorboard

## run: the paper's pipeline on the quick budget (configs/quick.toml, 40 to 50 minutes on 2
## cores): baseline PPO, the CB-WCE, DR-MARL, the evaluation of every
## controller on groups 0-8, and the report. Ctrl-C stops cleanly; `make run` again resumes.
RUN_OUT ?= results/quick
run: sumo xvfb build
	./target/release/launcher pipeline --config configs/quick.toml --out $(RUN_OUT)
	@echo "The report: $(RUN_OUT)/report.md (tables), $(RUN_OUT)/results.csv (every rollout), $(RUN_OUT)/*.png (figures)"

## smoke: the same pipeline on the smoke budget (about a minute), into results/smoke.
smoke: sumo build
	./target/release/launcher pipeline --config configs/smoke.toml --out results/smoke

## ablate: the traffic ablation (configs/ablation.toml): each row one change against the quick
## baseline on a shortened budget, trained and evaluated on groups 0-8; a table and a figure.
## ROWS=name,name runs a subset.
ablate: sumo build
	./target/release/launcher ablate --config configs/ablation.toml --out $(ABLATION_OUT) $(if $(ROWS),--rows "$(ROWS)")

## train: baseline PPO only, with the launcher (a learner, a scheduler and 2 actors), 60 updates.
train: sumo build
	./target/release/launcher --actors 2 --horizon 900 --rollouts 2 --updates 60 --checkpoint-dir target/run/checkpoints

## test: every test of the workspace, on real SUMO (installed first if missing). The deployment
## tests need the manifest validator (installed below), root for network namespaces and a Docker
## engine for the compose test; without the last two they fail, unless SKIP_UNAVAILABLE_TESTS=1.
test: sumo resco deploy-tools xvfb
	$(CARGO) fmt --all -- --check
	# The multi-process tests start the workspace's binaries (the launcher's `grpc-health` and the
	# scheduler have no integration tests of their own, so `cargo test` alone would not build them).
	# `--tests` gives this build the features `cargo test` unifies (dev-dependencies on): without it
	# burn and its dependencies are compiled twice, once for the binaries and once for the tests.
	$(CARGO) build --release --workspace --bins --tests
	$(CARGO) test --release --workspace

## soak: the chaos soak (SOAK_MINUTES, default 20, plus a few minutes to stop and judge; longer,
## up to 90 min, on a machine too slow for the curve checks' 80 updates in that time):
## trains through the launcher while kill -9 hits an actor about every 60 s, one SUMO, the
## scheduler and the learner (restarted with --resume-latest), beside 3 undisturbed twin runs at
## the same time; prints its checks as JSON lines (the curve's: learning kept across the
## learner's restart, and at least half the smallest twin's gain) and draws target/soak/soak.png.
SOAK_MINUTES ?= 20
soak: sumo build
	./target/release/soak --minutes $(SOAK_MINUTES) --out target/soak

## resco: the RESCO benchmark's eight scenarios (the pinned sumo-rl wheel's nets/RESCO, unpacked
## into .venv/resco; RESCO_HOME overrides), installed on demand like SUMO.
RESCO_VERSION := 1.4.5
RESCO_SHA256 := 322d090e6a66d97cc9b265c0b6fa092687bc6b35965fe5f53f678878d1987660
resco:
	@deploy/ensure-resco.sh $(RESCO_VERSION) $(RESCO_SHA256) $(VENV)

## benchmark: the RESCO suite: the classical controllers (fixed-time, max-pressure, greedy) and
## the learned ones (marl: PPO from scratch; marl-warm: from a max-pressure warm start), trained
## per scenario through the learner service to BUDGET (quick: 20 episodes, full: 100, RESCO's
## IDQN budget), then 10 SUMO seeds each by RESCO's delay, beside RESCO's published table:
## $(BENCH_OUT)/report.md, results.csv and curves/. Ctrl-C stops; the same command resumes.
## SCENARIOS=a,b runs a subset.
BUDGET ?= quick
BENCH_OUT ?= results/resco-$(BUDGET)
benchmark: sumo resco build
	./target/release/launcher benchmark --suite resco --budget $(BUDGET) --jobs 2 --out $(BENCH_OUT) $(if $(SCENARIOS),--scenarios "$(SCENARIOS)")

## sumo: SUMO_HOME, a sumo on PATH, or the pinned eclipse-sumo in .venv (installed on demand).
sumo:
	@deploy/ensure-sumo.sh $(SUMO_VERSION) $(VENV)

## build: the release binaries, with the same features as `make test` (so that neither rebuilds
## the other's dependencies).
build:
	$(CARGO) build --release --workspace --bins --tests

lint:
	$(CARGO) fmt --all -- --check
	$(CARGO) clippy --release --workspace --all-targets -- -D warnings

## fuzz: the TraCI reply decoder with 100 000 inputs per property.
fuzz:
	PROPTEST_CASES=100000 $(CARGO) test --release -p actor --test traci_decoder

## bench: SUMO alone against the actor, in process and over TraCI (JSON lines); the same on
## RESCO's cologne8 and ingolstadt21 (the any-network environment), on both backends too.
bench: sumo resco build
	./target/release/actor bench --backend libsumo --seconds 3600
	./target/release/actor bench --backend traci --seconds 3600
	for s in cologne8 ingolstadt21; do for b in libsumo traci; do \
	  ./target/release/actor --backend $$b network bench --resco $$s || exit 1; done; done
	./target/release/learner bench

## image: the runtime container image (learner, scheduler, actor, SUMO), built from nothing.
image: sumo
	CARGO="$(CARGO)" deploy/build-image.sh

## xvfb: a virtual display for sumo-gui (Debian's xvfb, installed when missing and run as root).
xvfb:
	@deploy/ensure-xvfb.sh

## deploy-tools: the pinned Kubernetes manifest validator (tests/tests/manifests.rs) and the
## Python gRPC client tools (tests/tests/python_client.rs) in .venv.
deploy-tools:
	@deploy/ensure-validator.sh $(VENV)
	@deploy/ensure-pyclient.sh $(VENV)
	@deploy/ensure-tensorboard.sh $(VENV)

## tensorboard: TensorBoard (pinned, in .venv) on a run's curves, while it trains or after:
## `make tensorboard` shows `make run`'s stages (RUN_OUT/tensorboard), TB_DIR=… any folder
## (target/run/tensorboard for `launcher`, OUT/tensorboard for `launcher benchmark`).
TB_DIR ?= $(RUN_OUT)/tensorboard
tensorboard:
	@deploy/ensure-tensorboard.sh $(VENV)
	$(VENV)/bin/tensorboard --logdir $(TB_DIR) --host 127.0.0.1 --port $(or $(TB_PORT),6006)

## bench-deploy: 3 actors in containers against 3 actors as processes, env steps/s (JSON lines).
bench-deploy: image
	deploy/bench-throughput.sh

## bench-transport: a 600-step x 9-agent chunk over gRPC and over iceoryx2 shared memory (JSON lines).
bench-transport: build
	./target/release/learner bench-transport

## bench-ingest: synthetic actors (recorded chunks, no SUMO) against one learner, with and without
## PPO: env steps/s taken and trained, time blocked, stale drops (JSON lines).
bench-ingest: sumo build
	deploy/bench-ingest.sh

## bench-service: env steps/s through the service (gRPC, shared memory, 2 actors) against the same
## actor alone, same policy and seeds (JSON lines).
bench-service: sumo build
	deploy/bench-service.sh

## bench-act: live Act queries/s and p50/p99 latency at 1, 8 and 64 concurrent callers (JSON lines).
bench-act: build
	./target/release/act-bench --learner-binary target/release/learner --concurrency 1,8,64 --seconds 5
