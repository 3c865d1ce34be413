#!/usr/bin/env bash
# A single-node Slurm (slurmctld + slurmd) on this machine, for tests and CI.
#
#   bash ops/slurm/local-slurm.sh start    # write the config, start munged if needed, both daemons
#   bash ops/slurm/local-slurm.sh status   # sinfo, and the daemons' pids
#   bash ops/slurm/local-slurm.sh stop     # stop the daemons started by `start`
#
# Needs root and the Debian packages slurm-wlm and munge.  Everything lives under
# $BRAINWAM_SLURM_DIR (default /tmp/brainwam-slurm); the system's /etc/slurm is never
# touched.  Afterwards: export SLURM_CONF=$BRAINWAM_SLURM_DIR/slurm.conf
#
# AuthInfo=cred_expire=10 makes a requeued job wait ~11 s instead of ~2 min before it
# may start again (read only when slurmctld starts, so it is in the file from the start).
#
# A cluster of N nodes on this one machine (N = 2..8), for the multi-node tests:
#
#   bash ops/slurm/local-slurm.sh --nodes 2 start|stop|status
#   bash ops/slurm/local-slurm.sh --nodes 2 down bwn2   # the node dies: every process in it
#   bash ops/slurm/local-slurm.sh --nodes 2 up bwn2     # ... and comes back (its slurmd again)
#
# Each node is a network namespace (bwn1, bwn2, ...; interface bw0 at $NET.11, $NET.12,
# ...) on a bridge whose host side, $NET.1, is slurmctld's address; each runs its own
# slurmd under its own hostname (a UTS namespace) with $DIR/hosts mounted over
# /etc/hosts, naming every node.  No route leads anywhere else.  Processes and files are shared with the host, as with a shared filesystem: one
# munged (its socket is a path), one store.  It has its own directory
# ($BRAINWAM_SLURM2_DIR, default /tmp/brainwam-slurm2) and ports, so it runs beside the
# single-node one; $DIR/site-setup.sh is the site setup file its jobs need
# (BRAINWAM_SLURM_SETUP: gloo on bw0).  SlurmdTimeout=10: a dead node is DOWN in 10-30 s.
set -euo pipefail

DIR="${BRAINWAM_SLURM_DIR:-/tmp/brainwam-slurm}"
CONF="$DIR/slurm.conf"
CTLD_PORT="${BRAINWAM_SLURM_CTLD_PORT:-16817}"
SLURMD_PORT="${BRAINWAM_SLURM_SLURMD_PORT:-16818}"

die() { echo "local-slurm: $*" >&2; exit 1; }

pid_alive() { [ -n "${1:-}" ] && kill -0 "$1" 2>/dev/null; }
pid_of() { [ -f "$1" ] && cat "$1" || true; }

# The settings both modes share: daemons as root, munge, state under $DIR, no
# accounting, quick scheduling and requeues.  $1: slurmd's spool, $2: its pid/log name.
conf_common() {
  cat <<EOF
SlurmUser=root
SlurmdUser=root
AuthType=auth/munge
AuthInfo=cred_expire=10
StateSaveLocation=$DIR/state
SlurmdSpoolDir=$1
SlurmctldPidFile=$DIR/slurmctld.pid
SlurmdPidFile=$DIR/$2.pid
SlurmctldLogFile=$DIR/log/slurmctld.log
SlurmdLogFile=$DIR/log/$2.log
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
MpiDefault=none
MailProg=/bin/true
SchedulerType=sched/backfill
# Look at pending jobs every 2 s: a requeued job becomes eligible when its hold ends,
# an event no scheduler pass is triggered by (the defaults are 30 s and 60 s).
SchedulerParameters=bf_interval=2,sched_interval=2
SelectType=select/cons_tres
SelectTypeParameters=CR_Core
ReturnToService=2
JobRequeue=1
MinJobAge=600
KillWait=10
EOF
}

write_conf() {
  mkdir -p "$DIR/state" "$DIR/spool" "$DIR/log"
  local host cpus mem
  host="$(hostname -s)"
  # Real CPU count and memory of this machine, as slurmd itself reports them.
  cpus="$(slurmd -C | sed -n 's/.*CPUs=\([0-9]*\).*/\1/p' | head -1)"
  mem="$(slurmd -C | sed -n 's/.*RealMemory=\([0-9]*\).*/\1/p' | head -1)"
  [ -n "$cpus" ] || cpus="$(nproc)"
  mem=$(( ${mem:-4000} * 9 / 10 ))
  cat > "$CONF.tmp" <<EOF
ClusterName=brainwam-local
SlurmctldHost=localhost
SlurmctldPort=$CTLD_PORT
SlurmdPort=$SLURMD_PORT
EOF
  conf_common "$DIR/spool" slurmd >> "$CONF.tmp"
  cat >> "$CONF.tmp" <<EOF
NodeName=localhost NodeHostname=$host CPUs=$cpus RealMemory=$mem State=UNKNOWN
PartitionName=debug Nodes=localhost Default=YES MaxTime=INFINITE State=UP
EOF
  mv "$CONF.tmp" "$CONF"
}

ensure_munge() {
  if munge -n >/dev/null 2>&1; then return; fi
  [ -f /etc/munge/munge.key ] || die "/etc/munge/munge.key missing (create it: mungekey --create)"
  mkdir -p /run/munge /var/log/munge /var/lib/munge
  chown munge:munge /run/munge /var/log/munge /var/lib/munge 2>/dev/null || true
  if id munge >/dev/null 2>&1; then
    runuser -u munge -- /usr/sbin/munged || /usr/sbin/munged --force
  else
    /usr/sbin/munged --force
  fi
  for _ in $(seq 50); do munge -n >/dev/null 2>&1 && return; sleep 0.1; done
  die "munged did not come up"
}

wait_idle() {
  for _ in $(seq 150); do
    state="$(SLURM_CONF=$CONF sinfo -h -N -o '%T' 2>/dev/null | head -1 || true)"
    case "$state" in idle|mixed|allocated) return 0 ;; esac
    sleep 0.2
  done
  echo "local-slurm: node not idle after 30 s (state: ${state:-none}); logs in $DIR/log" >&2
  tail -5 "$DIR/log/slurmctld.log" "$DIR/log/slurmd.log" >&2 || true
  return 1
}

start() {
  command -v slurmctld >/dev/null || die "slurmctld not found (apt-get install -y slurm-wlm munge)"
  [ "$(id -u)" = 0 ] || die "must run as root"
  if pid_alive "$(pid_of "$DIR/slurmctld.pid")" && pid_alive "$(pid_of "$DIR/slurmd.pid")"; then
    echo "local-slurm: already running (SLURM_CONF=$CONF)"
    return 0
  fi
  stop >/dev/null 2>&1 || true
  ensure_munge
  write_conf
  # -D: stay in the foreground (so they are plain children we can kill by pid);
  # -c: start clean, no jobs left over from a previous run.
  setsid slurmctld -D -c -f "$CONF" >>"$DIR/log/slurmctld.out" 2>&1 < /dev/null &
  echo $! > "$DIR/slurmctld.bg.pid"
  setsid slurmd -D -c -f "$CONF" -N localhost >>"$DIR/log/slurmd.out" 2>&1 < /dev/null &
  echo $! > "$DIR/slurmd.bg.pid"
  wait_idle
  SLURM_CONF=$CONF scontrol update nodename=localhost state=resume >/dev/null 2>&1 || true
  echo "local-slurm: up; export SLURM_CONF=$CONF"
}

stop() {
  local stopped=0
  for name in slurmd slurmctld; do
    for f in "$DIR/$name.bg.pid" "$DIR/$name.pid"; do
      pid="$(pid_of "$f")"
      if pid_alive "$pid"; then
        kill "$pid" 2>/dev/null || true
        for _ in $(seq 50); do pid_alive "$pid" || break; sleep 0.1; done
        pid_alive "$pid" && kill -9 "$pid" 2>/dev/null || true
        stopped=1
      fi
      rm -f "$f"
    done
  done
  [ "$stopped" = 1 ] && echo "local-slurm: stopped" || echo "local-slurm: not running"
}

status() {
  local ok=0
  for name in slurmctld slurmd; do
    pid="$(pid_of "$DIR/$name.pid")"
    if pid_alive "$pid"; then echo "$name: running (pid $pid)"; else echo "$name: stopped"; ok=1; fi
  done
  [ -f "$CONF" ] && SLURM_CONF=$CONF sinfo || true
  echo "SLURM_CONF=$CONF"
  return $ok
}

# -- N nodes, each a network namespace ------------------------------------------------

NODES=1
multi_settings() {
  DIR="${BRAINWAM_SLURM2_DIR:-/tmp/brainwam-slurm2}"
  CONF="$DIR/slurm.conf"
  CTLD_PORT="${BRAINWAM_SLURM2_CTLD_PORT:-16827}"
  SLURMD_PORT="${BRAINWAM_SLURM2_SLURMD_PORT:-16828}"
  # Namespace names and the subnet are machine-wide: give a second copy others.
  PREFIX="${BRAINWAM_SLURM2_PREFIX:-bwn}"
  NET="${BRAINWAM_SLURM2_NET:-10.77.0}"
  BRIDGE="${PREFIX}br"
  IFACE=bw0
}

node_names() { local i; for i in $(seq "$NODES"); do echo "$PREFIX$i"; done; }
node_addr() { echo "$NET.$(( 10 + ${1#"$PREFIX"} ))"; }

write_conf_multi() {
  local host cpus mem n nodes
  mkdir -p "$DIR/state" "$DIR/log"
  for n in $(node_names); do mkdir -p "$DIR/spool/$n"; done
  host="$(hostname -s)"
  cpus="$(slurmd -C | sed -n 's/.*CPUs=\([0-9]*\).*/\1/p' | head -1)"
  mem="$(slurmd -C | sed -n 's/.*RealMemory=\([0-9]*\).*/\1/p' | head -1)"
  [ -n "$cpus" ] || cpus="$(nproc)"
  # Every node sees all CPUs of the machine (slurmd drains a node configured with more
  # than it sees); the memory is split between them.
  mem=$(( ${mem:-4000} * 9 / 10 / NODES ))
  nodes="$(node_names | paste -sd, -)"
  {
    cat <<CONF
ClusterName=brainwam-local$NODES
SlurmctldHost=$host($NET.1)
SlurmctldPort=$CTLD_PORT
SlurmdPort=$SLURMD_PORT
CONF
    conf_common "$DIR/spool/%n" "slurmd.%n"
    # A node whose slurmd stops answering is DOWN after 10 s and its jobs are requeued
    # (NODE_FAIL); it returns to service when its slurmd registers again.
    echo "SlurmdTimeout=10"
    for n in $(node_names); do
      echo "NodeName=$n NodeAddr=$(node_addr "$n") NodeHostname=$n CPUs=$cpus RealMemory=$mem State=UNKNOWN"
    done
    echo "PartitionName=debug Nodes=$nodes Default=YES MaxTime=INFINITE State=UP"
  } > "$CONF.tmp"
  mv "$CONF.tmp" "$CONF"
  # The site setup file of this cluster's jobs: gloo on the nodes' interface.
  printf '# sourced by every job on the %s-node local cluster (BRAINWAM_SLURM_SETUP)\nexport GLOO_SOCKET_IFNAME=%s\n' \
    "$NODES" "$IFACE" > "$DIR/site-setup.sh"
}

net_up() {
  command -v ip >/dev/null || die "ip not found (apt-get install -y iproute2)"
  local n m
  ip link add "$BRIDGE" type bridge
  ip addr add "$NET.1/24" dev "$BRIDGE"
  ip link set "$BRIDGE" up
  for n in $(node_names); do
    ip netns add "$n"
    ip link add "${n}h" type veth peer name "$IFACE" netns "$n"
    ip link set "${n}h" master "$BRIDGE" up
    ip -n "$n" addr add "$(node_addr "$n")/24" dev "$IFACE"
    ip -n "$n" link set "$IFACE" up
    ip -n "$n" link set lo up
  done
  # The nodes' /etc/hosts: every node's name resolves to its address on the bridge (the
  # rendezvous host, gloo's own address), the controller's too.
  {
    echo "127.0.0.1 localhost"
    echo "::1 localhost ip6-localhost ip6-loopback"
    echo "$NET.1 $(hostname -s)"
    for m in $(node_names); do echo "$(node_addr "$m") $m"; done
  } > "$DIR/hosts"
  # What stop must take down, whatever the environment says then.
  printf 'NODES=%s\nPREFIX=%s\nNET=%s\nBRIDGE=%s\n' "$NODES" "$PREFIX" "$NET" "$BRIDGE" > "$DIR/network"
}

net_down() {
  local n
  for n in $(node_names); do
    ip netns del "$n" 2>/dev/null || true  # takes its end of the veth pair with it
  done
  ip link del "$BRIDGE" 2>/dev/null || true
  rm -f "$DIR/network"
}

load_network() { if [ -f "$DIR/network" ]; then . "$DIR/network"; fi; }

node_known() { node_names | grep -qx "$1" || die "no node $1 (nodes: $(node_names | paste -sd' ' -))"; }

start_slurmd() {
  local n="$1"
  # Into the node's network namespace (not `ip netns exec`: its fresh /sys hides the
  # cgroup mounts slurmd needs), then a UTS namespace for the hostname and a mount
  # namespace for /etc/hosts (slave: the host's later mounts still show).  The job
  # steps slurmd starts inherit all three.  Every step execs, so $! is slurmd's pid.
  setsid nsenter --net="/run/netns/$n" unshare --uts --mount --propagation slave \
    sh -c 'hostname "$1" && mount --bind "$3" /etc/hosts && exec slurmd -D -c -f "$2" -N "$1"' \
    sh "$n" "$CONF" "$DIR/hosts" >>"$DIR/log/slurmd.$n.out" 2>&1 < /dev/null &
  echo $! > "$DIR/slurmd.$n.bg.pid"
}

kill_pidfile() {
  local pid
  pid="$(pid_of "$1")"
  if pid_alive "$pid"; then
    kill "$pid" 2>/dev/null || true
    for _ in $(seq 50); do pid_alive "$pid" || break; sleep 0.1; done
    if pid_alive "$pid"; then kill -9 "$pid" 2>/dev/null || true; fi
  fi
  rm -f "$1"
}

kill_node_processes() {
  # Everything running in the node's namespace: its slurmd, the job steps and ranks.
  local pids
  pids="$(ip netns pids "$1" 2>/dev/null || true)"
  if [ -n "$pids" ]; then kill -9 $pids 2>/dev/null || true; fi
  rm -f "$DIR/slurmd.$1.bg.pid" "$DIR/slurmd.$1.pid"
}

wait_nodes_idle() {
  local want got=""
  want="$(node_names | sort | paste -sd' ' -)"
  for _ in $(seq 150); do
    got="$(SLURM_CONF=$CONF sinfo -h -N -t idle,mixed,allocated -o '%N' 2>/dev/null | sort -u | paste -sd' ' - || true)"
    [ "$got" = "$want" ] && return 0
    sleep 0.2
  done
  echo "local-slurm: nodes not all idle after 30 s (up: ${got:-none}); logs in $DIR/log" >&2
  SLURM_CONF=$CONF sinfo -N >&2 || true
  tail -5 "$DIR/log/slurmctld.log" "$DIR"/log/slurmd.*.log >&2 || true
  return 1
}

start_multi() {
  command -v slurmctld >/dev/null || die "slurmctld not found (apt-get install -y slurm-wlm munge)"
  command -v unshare >/dev/null || die "unshare not found (apt-get install -y util-linux)"
  [ "$(id -u)" = 0 ] || die "must run as root"
  if status_multi >/dev/null 2>&1; then
    echo "local-slurm: already running (SLURM_CONF=$CONF)"
    return 0
  fi
  stop_multi >/dev/null 2>&1 || true
  ensure_munge
  write_conf_multi
  net_up
  setsid slurmctld -D -c -f "$CONF" >>"$DIR/log/slurmctld.out" 2>&1 < /dev/null &
  echo $! > "$DIR/slurmctld.bg.pid"
  for n in $(node_names); do start_slurmd "$n"; done
  wait_nodes_idle
  echo "local-slurm: $NODES nodes up ($(node_names | paste -sd' ' -));" \
    "export SLURM_CONF=$CONF BRAINWAM_SLURM_SETUP=$DIR/site-setup.sh"
}

stop_multi() {
  local stopped=0 n f
  load_network
  for n in $(node_names); do
    for f in "$DIR/slurmd.$n.bg.pid" "$DIR/slurmd.$n.pid"; do
      if pid_alive "$(pid_of "$f")"; then stopped=1; fi
      kill_pidfile "$f"
    done
    kill_node_processes "$n"
  done
  for f in "$DIR/slurmctld.bg.pid" "$DIR/slurmctld.pid"; do
    if pid_alive "$(pid_of "$f")"; then stopped=1; fi
    kill_pidfile "$f"
  done
  net_down
  [ "$stopped" = 1 ] && echo "local-slurm: stopped" || echo "local-slurm: not running"
}

status_multi() {
  local ok=0 n pid
  load_network
  pid="$(pid_of "$DIR/slurmctld.pid")"
  if pid_alive "$pid"; then echo "slurmctld: running (pid $pid)"; else echo "slurmctld: stopped"; ok=1; fi
  for n in $(node_names); do
    pid="$(pid_of "$DIR/slurmd.$n.pid")"
    if pid_alive "$pid"; then
      echo "slurmd $n: running (pid $pid, $(node_addr "$n"))"
    else
      echo "slurmd $n: stopped"
      ok=1
    fi
  done
  if [ "$ok" = 0 ]; then SLURM_CONF=$CONF sinfo -N || true; fi
  echo "SLURM_CONF=$CONF"
  return $ok
}

node_down() {
  load_network
  node_known "$1"
  kill_node_processes "$1"
  echo "local-slurm: node $1 down (every process in it killed)"
}

node_up() {
  load_network
  node_known "$1"
  if pid_alive "$(pid_of "$DIR/slurmd.$1.pid")"; then
    echo "local-slurm: slurmd of $1 already running"
    return 0
  fi
  start_slurmd "$1"
  echo "local-slurm: slurmd of $1 started; it returns to service when it registers"
}

usage() {
  echo "usage: $0 [--nodes N] start|stop|status|conf  (N: 1, or 2..8 with also: down NODE | up NODE)" >&2
  exit 2
}

args=()
while [ $# -gt 0 ]; do
  case "$1" in
    --nodes) [ $# -ge 2 ] || usage; NODES="$2"; shift 2 ;;
    --nodes=*) NODES="${1#--nodes=}"; shift ;;
    *) args+=("$1"); shift ;;
  esac
done
set -- "${args[@]+"${args[@]}"}"
case "$NODES" in [1-8]) ;; *) die "--nodes $NODES: give a number from 1 to 8" ;; esac

if [ "$NODES" = 1 ]; then
  case "${1:-}" in
    start) start ;;
    stop) stop ;;
    status) status ;;
    conf) write_conf; echo "$CONF" ;;
    *) usage ;;
  esac
else
  multi_settings
  case "${1:-}" in
    start) start_multi ;;
    stop) stop_multi ;;
    status) status_multi ;;
    conf) write_conf_multi; echo "$CONF" ;;
    down) [ -n "${2:-}" ] || usage; node_down "$2" ;;
    up) [ -n "${2:-}" ] || usage; node_up "$2" ;;
    *) usage ;;
  esac
fi
