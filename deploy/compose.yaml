# The training service (learner, scheduler, actors) on one host (`docker-compose up`) or across
# a Swarm (`docker stack deploy -c deploy/compose.yaml traffic`). Build the image first:
# `make image` (deploy/build-image.sh).
#
#   LEARNER_TOKEN=$(openssl rand -hex 16) docker-compose -f deploy/compose.yaml -p traffic up -d --scale actor=3
#   docker-compose -f deploy/compose.yaml -p traffic down        # SIGTERM: the learner checkpoints
#
# Environment (with its default):
#   LEARNER_TOKEN        the bearer token of the learner's Trainer service (required)
#   TRAFFIC_IMAGE        dr-marl-traffic:latest
#   LEARNER_URL          http://learner:50051 (what the actors dial; another host's learner works too)
#   SCHEDULER_URL        http://scheduler:50061; SCHEDULER_PUBLISH 127.0.0.1:50061 (as LEARNER_PUBLISH)
#                        Under Swarm on a kernel without IPVS (no /proc/net/ip_vs: service VIPs
#                        and the routing mesh time out) use http://tasks.learner:50051 and
#                        http://tasks.scheduler:50061, DNS round robin to the tasks themselves
#   LEARNER_PUBLISH      127.0.0.1:50051, the host address the learner is published on; `50051`
#                        publishes it on every interface, for actors on other hosts;
#                        `127.0.0.1:` picks a free loopback port
#   LEARNER_ROLLOUTS     10 complete episodes per PPO update
#   LEARNER_CHECKPOINT_EVERY 10 updates between periodic checkpoints (one is always written on stop)
#   ACTOR_HORIZON        900 simulated seconds per episode; ACTOR_CHUNK_STEPS 600 steps per chunk;
#                        ACTOR_WINDOW_S 600 s per demand window; ACTOR_WARMUP_S 300 s of warm-up
#   ACTORS               2 replicas under Swarm (compose: --scale actor=N)
#   SHM_SIZE             1g of /dev/shm for the learner (the iceoryx2 transport, when actors share its host)
#
# Checkpoints go to the volume `state` (/data/checkpoints). Health checks ask the gRPC health
# service with the image's `grpc-health` probe. `docker-compose down` sends SIGTERM and waits
# stop_grace_period: the learner finishes its update and writes its checkpoint in that time.

services:
  learner:
    image: ${TRAFFIC_IMAGE:-dr-marl-traffic:latest}
    command:
      - learner
      - serve-train
      - --listen=0.0.0.0:50051
      - --checkpoint-dir=/data/checkpoints
      # The traffic PPO settings (configs/learner.toml says why they differ from CleanRL's).
      - --config=/app/configs/learner.toml
      # A restarted learner (or `up` after `down` without -v) continues from its checkpoint, with
      # the checkpoint's saved settings (--config and the two flags below then do not apply).
      - --resume-latest
      - --rollouts=${LEARNER_ROLLOUTS:-10}
      - --checkpoint-every=${LEARNER_CHECKPOINT_EVERY:-10}
      # Prometheus text on the compose network: http://learner:9100/metrics.
      - --metrics=0.0.0.0:9100
    environment:
      LEARNER_TOKEN: ${LEARNER_TOKEN:?set LEARNER_TOKEN to the bearer token}
    ports:
      - ${LEARNER_PUBLISH:-127.0.0.1:50051}:50051
    volumes:
      - state:/data
    # iceoryx2 keeps its segments in /dev/shm (Docker's default is 64 MB; a publisher of 2 MiB
    # chunks takes ~100 MB). Actors that share this host join with `ipc: service:learner`.
    shm_size: ${SHM_SIZE:-1g}
    ipc: shareable
    healthcheck:
      test: ["CMD", "grpc-health", "--addr", "http://127.0.0.1:50051", "--service", "traffic.v1.Trainer"]
      interval: 5s
      timeout: 3s
      retries: 3
      start_period: 20s
    stop_signal: SIGTERM
    stop_grace_period: 60s
    restart: unless-stopped
    deploy:
      replicas: 1
      restart_policy:
        condition: any
      resources:
        limits:
          memory: 4g

  scheduler:
    image: ${TRAFFIC_IMAGE:-dr-marl-traffic:latest}
    # The fixed even mixture; another mode: override the command (scheduler serve --help).
    command:
      - scheduler
      - serve
      - --listen=0.0.0.0:50061
      - --mode=fixed
      - --even
      - --metrics=0.0.0.0:9100
    environment:
      LEARNER_TOKEN: ${LEARNER_TOKEN:?set LEARNER_TOKEN to the bearer token}
    ports:
      - ${SCHEDULER_PUBLISH:-127.0.0.1:50061}:50061
    healthcheck:
      test: ["CMD", "grpc-health", "--addr", "http://127.0.0.1:50061", "--service", "traffic.v1.Scheduler"]
      interval: 5s
      timeout: 3s
      retries: 3
      start_period: 10s
    stop_signal: SIGTERM
    stop_grace_period: 20s
    restart: unless-stopped
    deploy:
      replicas: 1
      restart_policy:
        condition: any

  actor:
    image: ${TRAFFIC_IMAGE:-dr-marl-traffic:latest}
    command:
      - actor
      - --config=/app/configs/actor.toml
      - train-worker
      - --learner=${LEARNER_URL:-http://learner:50051}
      - --horizon=${ACTOR_HORIZON:-900}
      - --chunk-steps=${ACTOR_CHUNK_STEPS:-600}
      - --scheduler=${SCHEDULER_URL:-http://scheduler:50061}
      - --window-s=${ACTOR_WINDOW_S:-600}
      - --warmup-s=${ACTOR_WARMUP_S:-300}
      # Replicas share this command line: each draws its seed from its container's host name.
      - --seed=host
      # Each replica's counters, on its own address: http://<container>:9100/metrics.
      - --metrics=0.0.0.0:9100
    environment:
      LEARNER_TOKEN: ${LEARNER_TOKEN:?set LEARNER_TOKEN to the bearer token}
    # Started after the learner; until it answers, the actors retry with backoff (Swarm ignores
    # depends_on, and `docker stack` accepts only this list form).
    depends_on:
      - learner
      - scheduler
    stop_signal: SIGTERM
    stop_grace_period: 20s
    # A killed actor is started again and joins as a new run (compose: on-failure covers SIGKILL,
    # exit 137; Swarm: restart_policy).
    restart: on-failure
    deploy:
      replicas: ${ACTORS:-2}
      restart_policy:
        condition: on-failure
      resources:
        limits:
          cpus: "1"
          memory: 1g

volumes:
  state: {}
