# tether swarm in containers: a Zenoh router, the 9 robots of paper9 (one agent container
# each) and a monitor that records the run and exits when the swarm has met.
#
#   deploy/compose-up.sh --abort-on-container-exit --exit-code-from monitor
#       (base image + image build + up; then `docker-compose down -v` or `docker compose down -v`)
#   docker compose up --abort-on-container-exit --exit-code-from monitor      (v2, image built)
#   docker-compose up --abort-on-container-exit --exit-code-from monitor      (v1, Debian)
#
# The monitor's own exit status (tether monitor, agent/cli.py) is the stack's: 0 once the
# swarm has met with no broken link, 1 when the scenario's duration passed without that,
# 3 when the run failed (a robot died, no tick observed), 2 bad input;
# --abort-on-container-exit then stops every container and --exit-code-from makes that the
# exit status of `up`. Results go to ./results (or $TETHER_RESULTS_DIR):
# <scenario>.json (docs/design.md, Result metrics), <scenario>.mcap and the PNG figures.
#
# Environment (all optional):
#   TETHER_SCENARIO     scenario in scenarios/ (default paper9-fast: the guarded fast law,
#                       meets in about 9 s); its robot ids must be r1..r9, one service each
#                       (README "Docker Compose" for other scenarios)
#   TETHER_IMAGE        image (default tether:latest, made by deploy/build-image.sh)
#   TETHER_RESULTS_DIR  host folder for the results (default ./results; must exist and be
#                       writable by TETHER_UID)
#   TETHER_UID/GID      user the monitor runs as, so the results belong to you (default 1000;
#                       compose-up.sh sets your own)
#   TETHER_START_S      seconds from "every robot has a container" to tick 0 (default 10)
#   TETHER_DROP         agents drop each received state with this probability (default: the
#                       scenario's packet_loss); docker-compose.faults.yml sets 0.3
#   TETHER_INSECURE     1: no keys (default: the monitor makes a key per robot and the roster
#                       for the run in the `keys` tmpfs; every message signed and verified)
#   TETHER_DATAGRAM_PORT  UDP port of the agents' datagram states (default 7450; off: states
#                       over Zenoh through the router)
# Networking: every node connects to the router (tcp/router:7447), multicast scouting off;
# the agents also send their states to each other as UDP datagrams (r1:7450, ...).
# Logs: one JSON object per line on stderr, each naming its robot ("robot": "r3").

x-node: &node
  image: ${TETHER_IMAGE:-tether:latest}
  init: true                      # tini as PID 1: signals reach tether, zombies are reaped
  entrypoint: ["bash", "/opt/compose/node.sh"]
  environment: &environment
    TETHER_SCENARIO: ${TETHER_SCENARIO:-paper9-fast}
    TETHER_START_S: ${TETHER_START_S:-10}
    TETHER_DROP: ${TETHER_DROP:-}
    TETHER_INSECURE: ${TETHER_INSECURE:-}
    TETHER_DATAGRAM_PORT: ${TETHER_DATAGRAM_PORT:-}
  volumes:
    - ./deploy/compose-node.sh:/opt/compose/node.sh:ro
    - ./scenarios:/work/scenarios:ro
    - clock:/clock
    - keys:/keys
  stop_grace_period: 10s

x-agent: &agent
  <<: *node
  depends_on: [router, monitor]

services:
  router:
    <<: *node
    command: [router]

  monitor:
    <<: *node
    command: [monitor]
    depends_on: [router]
    user: "${TETHER_UID:-1000}:${TETHER_GID:-1000}"
    volumes:
      - ./deploy/compose-node.sh:/opt/compose/node.sh:ro
      - ./scenarios:/work/scenarios:ro
      - clock:/clock
      - keys:/keys
      - ${TETHER_RESULTS_DIR:-./results}:/work/results

  # One service per robot: the service name is the robot id (and its host name).
  r1: {<<: *agent, command: [agent, r1]}
  r2: {<<: *agent, command: [agent, r2]}
  r3: {<<: *agent, command: [agent, r3]}
  r4: {<<: *agent, command: [agent, r4]}
  r5: {<<: *agent, command: [agent, r5]}
  r6: {<<: *agent, command: [agent, r6]}
  r7: {<<: *agent, command: [agent, r7]}
  r8: {<<: *agent, command: [agent, r8]}
  r9: {<<: *agent, command: [agent, r9]}

volumes:
  # The monitor's t0 for the agents: a tmpfs, so every `up` starts from an empty clock.
  clock:
    driver_opts:
      type: tmpfs
      device: tmpfs
      o: "size=64k,mode=1777"
  # The run's keys and roster (compose-node.sh monitor makes them before t0): a tmpfs, new
  # every `up`, never on disk.
  keys:
    driver_opts:
      type: tmpfs
      device: tmpfs
      o: "size=256k,mode=1777"
