#!/usr/bin/env bash
# Entry point of the services of docker-compose.yml (runs inside the tether image; the
# compose file mounts it read-only). One role per service:
#
#   compose-node.sh router          the Zenoh router the agents and the monitor connect to
#   compose-node.sh monitor         picks the swarm's t0, records, writes results, exits with
#                                   the monitor's status (0 met with no broken link, 1 not
#                                   within the scenario's duration, 3 the run failed)
#   compose-node.sh agent ID        robot ID of the scenario
#
# Usage: compose-node.sh router | monitor | agent ID
#
# Shared start time: the monitor waits until every robot of the scenario has a container
# (its service name resolves on the Compose network), then writes t0 = now + TETHER_START_S
# into the shared clock volume; every agent waits for that file and starts with --t0 t0, so
# all agents hold their start positions until every peer is up and run their first tick
# together (a robot that moved before a peer appeared could miss a link the scenario needs).
#
# Environment (set in docker-compose.yml):
#   TETHER_SCENARIO  scenario name: $TETHER_SCENARIOS/$TETHER_SCENARIO.toml (default paper9-fast)
#   TETHER_SCENARIOS folder of the scenarios (default /work/scenarios, mounted by Compose)
#   TETHER_SWARM     swarm name (default: the scenario name)
#   TETHER_ROUTER    router endpoint (default tcp/router:7447)
#   TETHER_DROP      agents drop each received state with this probability (fault layer;
#                    empty: the scenario's [sim] packet_loss)
#   TETHER_START_S   seconds from "every robot has a container" to tick 0 (default 10)
#   TETHER_WAIT_S    give up waiting for containers / the clock after this (default 120)
#   TETHER_DURATION  monitor: stop after this much robot time (default: the scenario's)
#   TETHER_CLOCK     shared clock file (default /clock/t0)
#   TETHER_RESULTS   monitor: output folder (default /work/results)
#   TETHER_KEYS      keys of the run (default /keys, a tmpfs volume): the monitor makes a key per
#                    robot, an operator key and the roster (`tether keys new`) before it writes
#                    t0; every agent signs with its own key and verifies against the roster
#                    (docs/design.md, Trust). `docker compose exec monitor tether estop --reset
#                    --swarm S --connect tcp/router:7447 --key /keys/operator.key --roster
#                    /keys/roster.toml` releases an e-stop. One volume for every container of one
#                    host's demo stack; a real fleet gives each robot only its own key.
#   TETHER_INSECURE  1: no keys, nothing signed or verified (an experiment; loud in the logs)
#   TETHER_DATAGRAM_PORT  UDP port of the agents' datagram states (default 7450; off: Zenoh)
set -euo pipefail

die() { echo "compose-node: error: $*" >&2; exit 2; }

SCENARIO_NAME="${TETHER_SCENARIO:-paper9-fast}"
SCENARIOS_DIR="${TETHER_SCENARIOS:-/work/scenarios}"
SCENARIO="$SCENARIOS_DIR/${SCENARIO_NAME}.toml"
SWARM="${TETHER_SWARM:-$SCENARIO_NAME}"
ROUTER="${TETHER_ROUTER:-tcp/router:7447}"
START_S="${TETHER_START_S:-10}"
WAIT_S="${TETHER_WAIT_S:-120}"
CLOCK="${TETHER_CLOCK:-/clock/t0}"
KEYS="${TETHER_KEYS:-/keys}"
trust() { # trust NAME: the node's key and the roster (the monitor: the roster only), or --insecure
    if [[ "${TETHER_INSECURE:-}" == 1 ]]; then echo --insecure; return; fi
    [[ -z "${1:-}" ]] || echo --key "$KEYS/$1.key"
    echo --roster "$KEYS/roster.toml"
}
RESULTS="${TETHER_RESULTS:-/work/results}"

role="${1:-}"
case "$role" in
    -h|--help) awk 'NR > 1 && /^#/ { sub(/^# ?/, ""); print; next } NR > 1 { exit }' "$0"; exit 0 ;;
    router)
        exec tether router --listen "tcp/[::]:7447" --no-multicast-scouting ;;
    monitor|agent) ;;
    *) die "unknown role '${role}' (router | monitor | agent ID)" ;;
esac
[[ -f "$SCENARIO" ]] || die "no scenario $SCENARIO (TETHER_SCENARIO=$SCENARIO_NAME; files: $(cd "$SCENARIOS_DIR" && echo *.toml))"

if [[ "$role" == agent ]]; then
    id="${2:-}"
    [[ -n "$id" ]] || die "agent needs a robot id"
    # Wait for the monitor's t0 (a file left from an earlier run names a past time: ignored).
    waited=0
    t0=""
    while :; do
        if [[ -s "$CLOCK" ]]; then
            t0="$(cat "$CLOCK")"
            if [[ "$t0" =~ ^[0-9]+$ ]] && ((t0 > $(date +%s))); then break; fi
        fi
        ((waited < WAIT_S * 5)) || die "robot $id: no start time in $CLOCK after ${WAIT_S} s (is the monitor running?)"
        sleep 0.2
        waited=$((waited + 1))
    done
    drop=()
    [[ -z "${TETHER_DROP:-}" ]] || drop=(--drop "$TETHER_DROP")
    datagrams=()
    port="${TETHER_DATAGRAM_PORT:-7450}"
    if [[ "$port" != off ]]; then
        [[ "$port" =~ ^[0-9]+$ ]] && ((port >= 1 && port <= 65535)) ||
            die "TETHER_DATAGRAM_PORT must be a port in [1, 65535] or off, got '$port'"
        read -r -a peers < <(python -c 'import sys, tomllib
s = tomllib.load(open(sys.argv[1], "rb"))
print(" ".join(r["id"] + ":" + sys.argv[3] for r in s["robots"] if r["id"] != sys.argv[2]))' "$SCENARIO" "$id" "$port")
        datagrams=(--datagram-listen "0.0.0.0:$port")
        ((${#peers[@]} == 0)) || datagrams+=(--datagram-peers "${peers[@]}")
    fi
    # shellcheck disable=SC2046 # word splitting of trust's flags is intended
    exec tether agent --scenario "$SCENARIO" --id "$id" --swarm "$SWARM" --t0 "$t0" \
        --connect "$ROUTER" ${drop[@]+"${drop[@]}"} ${datagrams[@]+"${datagrams[@]}"} $(trust "$id")
fi

# --- monitor ---------------------------------------------------------------------------
# The scenario's robot ids and duration (tomllib: the image's Python is 3.11).
read -r -a ids < <(python -c 'import sys, tomllib
s = tomllib.load(open(sys.argv[1], "rb"))
print(" ".join(r["id"] for r in s["robots"]))' "$SCENARIO")
duration="${TETHER_DURATION:-$(python -c 'import sys, tomllib
print(tomllib.load(open(sys.argv[1], "rb"))["sim"]["duration"])' "$SCENARIO")}"
((${#ids[@]})) || die "$SCENARIO has no robots"

rm -f "$CLOCK"
if [[ "${TETHER_INSECURE:-}" != 1 ]]; then
    # Keys for this run, before t0 (agents start only once t0 is written). Readable by the
    # agents' user: they run in other containers of this stack.
    rm -f "$KEYS"/*.key "$KEYS"/roster.toml
    # Its summary is for people; the monitor's log is JSON lines (one event each), so say it as one.
    tether keys new "$KEYS" --scenario "$SCENARIO" --operators operator --force >/dev/null
    printf '{"ts":%s,"level":"info","robot":"monitor","event":"keys_made","keys":"%s","robots":%d,"operators":["operator"]}\n' \
        "$(date +%s.%N)" "$KEYS" "${#ids[@]}" >&2
    if [[ -d "$KEYS" ]]; then find "$KEYS" -maxdepth 1 -name '*.key' -exec chmod 0644 {} +; fi
fi
start=$SECONDS
for id in "${ids[@]}"; do
    until getent hosts "$id" >/dev/null; do
        ((SECONDS - start < WAIT_S)) ||
            die "robot $id of $SCENARIO_NAME has no container after ${WAIT_S} s (docker-compose.yml has services r1..r9; see README 'Docker Compose')"
        sleep 0.2
    done
done
t0=$(($(date +%s) + START_S))
echo "$t0" >"$CLOCK.tmp"
mv -f "$CLOCK.tmp" "$CLOCK"
echo "{\"ts\":$(date +%s),\"level\":\"info\",\"robot\":\"monitor\",\"event\":\"t0\",\"t0\":$t0,\"robots\":${#ids[@]},\"scenario\":\"$SCENARIO_NAME\"}" >&2

mkdir -p "$RESULTS"
out="$RESULTS/$SCENARIO_NAME"
rm -f "$out.json" "$out.mcap"
# The monitor's exit status is the stack's (agent/cli.py): 0 met with no broken link, 1 not
# (the result is still written), 3 the run failed (a robot died, no tick observed).
status=0
# shellcheck disable=SC2046
tether monitor --swarm "$SWARM" --scenario "$SCENARIO" --t0 "$t0" --connect "$ROUTER" $(trust "") \
    --until-converged --duration "$duration" --quiet --json "$out.json" --mcap "$out.mcap" || status=$?
if [[ -s "$out.json" && -s "$out.mcap" ]]; then
    if figures="$(tether plot "$out.mcap" --out "$RESULTS" --scenario "$SCENARIO")"; then
        files="$(printf '"%s",' $figures)"
        echo "{\"ts\":$(date +%s),\"level\":\"info\",\"robot\":\"monitor\",\"event\":\"figures\",\"files\":[${files%,}]}" >&2
    else
        echo "{\"ts\":$(date +%s),\"level\":\"error\",\"robot\":\"monitor\",\"event\":\"figures_failed\"}" >&2
    fi
fi
exit "$status"
