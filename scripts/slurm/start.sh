#!/usr/bin/env bash
# Starts a real single-node Slurm on this machine for tests/batch.rs (Debian's slurm-wlm and munge,
# installed by scripts/setup.sh --test): a munge key if there is none, munged as user munge, a
# slurm.conf for this host (one partition 'debug', proctrack/linuxproc, task/none, no accounting),
# slurmctld and slurmd without systemd; then waits until sinfo shows the node idle.
# Idempotent: when both daemons run with this configuration and the node answers, it only checks.
# Needs root. As another user it says so and exits 0 (tests/batch.rs then skips, or fails under
# ENDOSFM_REQUIRE_ORACLES with the reason). Exit 1 when Slurm cannot be started, with the reason.
#
#   scripts/slurm/start.sh            start (or check) the cluster
#   scripts/slurm/start.sh --stop     stop the daemons this script started (by their pid files)
set -euo pipefail

say() { printf '[slurm] %s\n' "$*" >&2; }
die() { printf '[slurm] error: %s\n' "$*" >&2; exit 1; }

CONF=/etc/slurm/slurm.conf
CTLD_PID=/run/slurmctld.pid
SLURMD_PID=/run/slurmd.pid
MUNGE_PID=/run/munge/munged.pid
LOGDIR=/var/log/slurm

alive() { [ -f "$1" ] && kill -0 "$(cat "$1")" 2>/dev/null; }
stop() { # stops the daemon whose pid file is $1, if it runs
  if alive "$1"; then
    local pid; pid="$(cat "$1")"
    kill "$pid" 2>/dev/null || true
    for _ in $(seq 50); do kill -0 "$pid" 2>/dev/null || break; sleep 0.1; done
  fi
  rm -f "$1"
}

if [ "${1:-}" = "--stop" ]; then
  [ "$(id -u)" = 0 ] || die "only root can stop the test cluster"
  stop "$SLURMD_PID"; stop "$CTLD_PID"
  say "stopped slurmd and slurmctld"
  exit 0
fi

if [ "$(id -u)" != 0 ]; then
  if sinfo -h -o %T 2>/dev/null | grep -qx idle; then
    say "not root, but a Slurm cluster answers: $(sinfo -h -o '%P %N %T' | head -n1)"
  else
    say "not root: cannot start Slurm here (run scripts/slurm/start.sh as root); tests/batch.rs will skip"
  fi
  exit 0
fi

for tool in munged slurmctld slurmd sinfo sbatch; do
  command -v "$tool" >/dev/null 2>&1 || die "$tool not found: install slurm-wlm and munge (scripts/setup.sh --test as root)"
done

# --- munge ----------------------------------------------------------------------------------------
install -d -o munge -g munge -m 0700 /etc/munge /var/lib/munge /var/log/munge
install -d -o munge -g munge -m 0755 /run/munge
if [ ! -s /etc/munge/munge.key ]; then
  say "generating /etc/munge/munge.key"
  dd if=/dev/urandom bs=1 count=1024 of=/etc/munge/munge.key status=none
fi
chown munge:munge /etc/munge/munge.key
chmod 0400 /etc/munge/munge.key
if ! munge -n </dev/null 2>/dev/null | unmunge >/dev/null 2>&1; then
  rm -f "$MUNGE_PID" /run/munge/munge.socket.2 /run/munge/munge.socket.2.lock
  say "starting munged"
  runuser -u munge -- /usr/sbin/munged --force \
    || die "munged did not start (see /var/log/munge/munged.log)"
  for _ in $(seq 50); do munge -n </dev/null 2>/dev/null | unmunge >/dev/null 2>&1 && break; sleep 0.1; done
  munge -n </dev/null | unmunge >/dev/null 2>&1 || die "munge does not answer (see /var/log/munge/munged.log)"
fi

# --- slurm.conf -----------------------------------------------------------------------------------
HOST="$(hostname -s 2>/dev/null || uname -n | cut -d. -f1)"
CPUS="$(nproc)"
MEM_MB="$(awk '/^MemTotal:/ {print int($2 / 1024)}' /proc/meminfo)"  # as free -m, without procps
# Leave the system and the daemons a margin: a tenth of the memory, at least 512 MiB.
MARGIN=$(( MEM_MB / 10 > 512 ? MEM_MB / 10 : 512 ))
REAL_MEM=$(( MEM_MB - MARGIN ))
[ "$REAL_MEM" -gt 256 ] || die "only ${MEM_MB} MiB of memory: too little for a Slurm node"

new_conf="$(mktemp)"
cat >"$new_conf" <<EOF
# Written by scripts/slurm/start.sh for tests on this host (single node, no accounting).
ClusterName=endosfm-test
SlurmctldHost=${HOST}(127.0.0.1)
SlurmUser=root
SlurmdUser=root
AuthType=auth/munge
CredType=cred/munge
MpiDefault=none
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
SelectType=select/cons_tres
SelectTypeParameters=CR_CPU_Memory
SchedulerType=sched/backfill
ReturnToService=2
AccountingStorageType=accounting_storage/none
JobAcctGatherType=jobacct_gather/none
JobCompType=jobcomp/none
StateSaveLocation=/var/spool/slurmctld
SlurmdSpoolDir=/var/spool/slurmd
SlurmctldPidFile=${CTLD_PID}
SlurmdPidFile=${SLURMD_PID}
SlurmctldLogFile=${LOGDIR}/slurmctld.log
SlurmdLogFile=${LOGDIR}/slurmd.log
SlurmctldTimeout=30
SlurmdTimeout=60
InactiveLimit=0
KillWait=10
MinJobAge=300
NodeName=${HOST} NodeAddr=127.0.0.1 CPUs=${CPUS} RealMemory=${REAL_MEM} State=UNKNOWN
PartitionName=debug Nodes=${HOST} Default=YES MaxTime=INFINITE State=UP
EOF

install -d -m 0755 /etc/slurm "$LOGDIR" /var/spool/slurmctld /var/spool/slurmd
changed=1
if [ -f "$CONF" ] && cmp -s "$new_conf" "$CONF"; then changed=0; fi
if [ "$changed" = 1 ]; then
  say "writing $CONF (node $HOST: $CPUS CPUs, $REAL_MEM MiB)"
  install -m 0644 "$new_conf" "$CONF"
fi
rm -f "$new_conf"

node_state() { sinfo -h -N -n "$HOST" -o %T 2>/dev/null | head -n1; }

if [ "$changed" = 0 ] && alive "$CTLD_PID" && alive "$SLURMD_PID" && [ "$(node_state)" = idle ]; then
  say "running: $(sinfo -h -o '%P %N %T %c CPUs %m MiB' | head -n1)"
  exit 0
fi

# --- daemons --------------------------------------------------------------------------------------
t0=$(date +%s)
if [ "$changed" = 1 ] || ! alive "$CTLD_PID"; then
  stop "$SLURMD_PID"; stop "$CTLD_PID"
  say "starting slurmctld"
  # -c: a clean start (no jobs or node states from an earlier configuration).
  slurmctld -c || die "slurmctld did not start: $(tail -n 5 "$LOGDIR/slurmctld.log" 2>/dev/null | tr '\n' ' ')"
fi
if ! alive "$SLURMD_PID"; then
  say "starting slurmd"
  slurmd -c || die "slurmd did not start: $(tail -n 5 "$LOGDIR/slurmd.log" 2>/dev/null | tr '\n' ' ')"
fi

for _ in $(seq 60); do
  state="$(node_state)"
  case "$state" in
    idle|mixed|allocated) break ;;
    down*|drain*|drained*)
      scontrol update NodeName="$HOST" State=RESUME 2>/dev/null || true ;;
  esac
  sleep 1
done
state="$(node_state)"
case "$state" in
  idle|mixed|allocated) ;;
  *) die "node $HOST is '${state:-unknown}' after 60 s: $(scontrol show node "$HOST" 2>&1 | grep -i reason | tr -s ' ') $(tail -n 5 "$LOGDIR/slurmctld.log" 2>/dev/null | tr '\n' ' ')" ;;
esac
say "running after $(( $(date +%s) - t0 )) s: $(sinfo -h -o '%P %N %T %c CPUs %m MiB' | head -n1)"
