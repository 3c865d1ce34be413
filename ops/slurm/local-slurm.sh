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
set -euo pipefail

DIR="${BRAINWAM_SLURM_DIR:-/tmp/brainwam-slurm}"
CONF="$DIR/slurm.conf"
CTLD_PORT="${BRAINWAM_SLURM_CTLD_PORT:-16817}"
SLURMD_PORT="${BRAINWAM_SLURM_SLURMD_PORT:-16818}"

die() { echo "local-slurm: $*" >&2; exit 1; }

pid_alive() { [ -n "${1:-}" ] && kill -0 "$1" 2>/dev/null; }
pid_of() { [ -f "$1" ] && cat "$1" || true; }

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
SlurmUser=root
SlurmdUser=root
AuthType=auth/munge
AuthInfo=cred_expire=10
StateSaveLocation=$DIR/state
SlurmdSpoolDir=$DIR/spool
SlurmctldPidFile=$DIR/slurmctld.pid
SlurmdPidFile=$DIR/slurmd.pid
SlurmctldLogFile=$DIR/log/slurmctld.log
SlurmdLogFile=$DIR/log/slurmd.log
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

case "${1:-}" in
  start) start ;;
  stop) stop ;;
  status) status ;;
  conf) write_conf; echo "$CONF" ;;
  *) echo "usage: $0 start|stop|status|conf" >&2; exit 2 ;;
esac
