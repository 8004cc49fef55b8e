#!/usr/bin/env bash
# The scale-out deployment on one machine without Docker, every port on 127.0.0.1 (docs/scale.md):
# a Ray head and one more Ray node, a milvus-lite server and two `lidarplace serve` replicas that share both.
#
#   docker/local-cluster.sh start DIR       start everything; DIR holds state, logs, PIDs and the API key
#   docker/local-cluster.sh stop DIR        end exactly what `start` started (by its process groups)
#   docker/local-cluster.sh stop-node DIR   stop the second Ray node (until the cluster has noticed)
#   docker/local-cluster.sh start-node DIR  start the second Ray node again (after it was stopped or killed)
#   docker/local-cluster.sh start-milvus DIR  start the milvus-lite server again (after it was killed)
#
# Ports (environment): RAY_PORT 6390, MILVUS_PORT 19531, PORT_A 8001, PORT_B 8002. VENV: the virtual
# environment (default .venv beside this folder). The replicas share DIR/databases (manifests and SQLite
# files) and the Milvus server (vectors), encode their jobs on the Ray cluster, accept the key in DIR/api_key
# and run jobs on sequences under DIR/sequences. Each component runs in its own process group, whose id is
# in DIR/pids/NAME; `stop` sends that group SIGTERM, then SIGKILL to what is left after 10 s.
set -euo pipefail

command=${1:-}
dir=${2:-}
if [[ -z $command || -z $dir ]]; then
    echo "usage: $0 start|stop|stop-node|start-node|start-milvus DIR" >&2
    exit 2
fi
here=$(cd "$(dirname "$0")/.." && pwd)
venv=${VENV:-$here/.venv}
ray_port=${RAY_PORT:-6390}
milvus_port=${MILVUS_PORT:-19531}
port_a=${PORT_A:-8001}
port_b=${PORT_B:-8002}
mkdir -p "$dir"
dir=$(cd "$dir" && pwd)
pids=$dir/pids
logs=$dir/logs
# Ray's sockets live under its temp dir, whose paths must stay short (a Unix socket path has 107 bytes)
ray_tmp=/tmp/lidarplace-ray-$ray_port
# Ray rewrites 127.0.0.1 to the machine's own address unless it believes it runs one node alone: this setting
# (named for Windows and macOS) keeps the head, and the replicas' job processes that join it, on loopback.
export RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0

# `run NAME COMMAND...`: COMMAND in a new process group whose id goes to DIR/pids/NAME, in the background
run() {
    local name=$1
    shift
    rm -f "$pids/$name"  # one left by a run that was killed names a group that is gone
    setsid bash -c 'echo $$ > "$0"; exec "$@"' "$pids/$name" "$@" >>"$logs/$name.log" 2>&1 &
    for _ in $(seq 50); do [[ -s $pids/$name ]] && return 0; sleep 0.1; done
    echo "$name did not start (log: $logs/$name.log)" >&2
    return 1
}

# `wait_port NAME PORT SECONDS`: until something listens on 127.0.0.1:PORT, or fail naming the log
wait_port() {
    local deadline=$((SECONDS + $3))
    until (exec 3<>"/dev/tcp/127.0.0.1/$2") 2>/dev/null; do
        if ((SECONDS >= deadline)); then
            echo "$1 is not listening on 127.0.0.1:$2 after $3 s (log: $logs/$1.log)" >&2
            return 1
        fi
        sleep 0.2
    done
}

# `wait_ray_cpus N`: until the Ray cluster's live nodes have N CPUs (a node started has registered, one killed
# has been noticed)
wait_ray_cpus() {
    "$venv/bin/python" - "$ray_port" "$1" <<'EOF'
import sys, time
from ray._raylet import GcsClient
client, wanted, deadline = GcsClient(address=f"127.0.0.1:{sys.argv[1]}"), float(sys.argv[2]), time.time() + 60
while True:
    alive = [node for node in client.get_all_node_info(timeout=10).values() if node.state == 0]
    cpus = sum(node.resources_total.get("CPU", 0) for node in alive)
    if cpus == wanted:
        break
    if time.time() > deadline:
        sys.exit(f"the Ray cluster at 127.0.0.1:{sys.argv[1]} has {cpus:g} CPUs on live nodes after 60 s; "
                 f"expected {wanted:g}")
    time.sleep(0.5)
EOF
}

start_node() {
    # `ray start` would rewrite --node-ip-address 127.0.0.1 to the machine's address, and refuses a second node
    # with the setting above: the node starts with Ray's own command, its loopback address taken as given
    run ray-node env -u RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER "$venv/bin/python" -c '
import sys
import ray._private.services as services
services.resolve_ip_for_localhost = lambda host: host  # 127.0.0.1 stays 127.0.0.1
from ray.scripts.scripts import main
sys.argv[0] = "ray"
main()' start --block --address "127.0.0.1:$ray_port" --node-ip-address 127.0.0.1 --num-cpus 1 \
        --object-store-memory 100000000 --temp-dir "$ray_tmp" --disable-usage-stats
}

start_milvus() {
    run milvus "$venv/bin/milvus-lite" server --data-dir "$dir/milvus" --host 127.0.0.1 --port "$milvus_port"
    wait_port milvus "$milvus_port" 60
}

start() {
    if [[ -d $pids ]] && compgen -G "$pids/*" >/dev/null; then
        echo "$dir holds a running deployment's PIDs ($pids); run: $0 stop $dir" >&2
        exit 1
    fi
    mkdir -p "$pids" "$logs" "$dir/databases" "$dir/sequences" "$dir/milvus"
    [[ -s $dir/api_key ]] || "$venv/bin/python" -c 'import secrets; print(secrets.token_urlsafe(24))' >"$dir/api_key"
    local digest
    digest=$(tr -d '\n' <"$dir/api_key" | sha256sum | cut -d' ' -f1)

    run ray-head "$venv/bin/ray" start --head --block --port "$ray_port" --node-ip-address 127.0.0.1 --num-cpus 1 \
        --include-dashboard false --ray-client-server-port "$((ray_port + 1))" --object-store-memory 100000000 \
        --temp-dir "$ray_tmp" --disable-usage-stats
    wait_port ray-head "$ray_port" 60
    wait_ray_cpus 1
    start_node
    start_milvus
    wait_ray_cpus 2

    local replica port
    for replica in a b; do
        port=$port_a
        [[ $replica == b ]] && port=$port_b
        mkdir -p "$dir/replica-$replica"
        ln -sfn "$dir/databases" "$dir/replica-$replica/databases"
        run "replica-$replica" env LIDARPLACE_DATA="$dir/replica-$replica" LIDARPLACE_DEMO=false \
            LIDARPLACE_JOB_ROOTS="[\"$dir/sequences\"]" LIDARPLACE_API_KEY_HASHES="[\"$digest\"]" \
            LIDARPLACE_RAY_ADDRESS="127.0.0.1:$ray_port" LIDARPLACE_MILVUS_URI="http://127.0.0.1:$milvus_port" \
            LIDARPLACE_ENCODE_THREADS=1 \
            "$venv/bin/lidarplace" serve --host 127.0.0.1 --port "$port"
    done
    wait_port replica-a "$port_a" 120
    wait_port replica-b "$port_b" 120
    echo "replicas at http://127.0.0.1:$port_a and http://127.0.0.1:$port_b (API key in $dir/api_key)," \
        "Ray at 127.0.0.1:$ray_port, Milvus at http://127.0.0.1:$milvus_port"
}

# `stop_one NAME`: end the process group DIR/pids/NAME names (SIGTERM, SIGKILL after 10 s)
stop_one() {
    local file=$pids/$1 group
    [[ -s $file ]] || return 0
    group=$(<"$file")
    if kill -TERM -- "-$group" 2>/dev/null; then
        for _ in $(seq 100); do kill -0 -- "-$group" 2>/dev/null || break; sleep 0.1; done
        kill -KILL -- "-$group" 2>/dev/null || true
    fi
    rm -f "$file"
}

stop() {
    local name
    for name in replica-a replica-b milvus ray-node ray-head; do
        stop_one "$name"
    done
    rm -rf "$ray_tmp"
}

case $command in
    start) start ;;
    stop) stop ;;
    stop-node) stop_one ray-node && wait_ray_cpus 1 ;;
    start-node) wait_ray_cpus 1 && start_node && wait_ray_cpus 2 ;;
    start-milvus) start_milvus ;;
    *) echo "unknown command $command; expected start, stop, stop-node, start-node or start-milvus" >&2; exit 2 ;;
esac
