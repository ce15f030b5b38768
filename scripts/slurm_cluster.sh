#!/usr/bin/env bash
# A one-node Slurm cluster in a folder, for the tests (and for trying `depthgen slurm` on a
# workstation): Debian's slurmctld, slurmd and munge, started by hand (no systemd), as root.
#   scripts/slurm_cluster.sh start DIR [CPUS]   write DIR/slurm.conf, start munged, slurmctld,
#                                              slurmd; wait until the node is idle; print
#                                              `export SLURM_CONF=DIR/slurm.conf`
#   scripts/slurm_cluster.sh stop DIR          stop the three daemons (by their pid files)
#   scripts/slurm_cluster.sh check             say why a cluster cannot start here (exit 1), or
#                                              nothing (exit 0)
# Ports are picked free at start; two clusters in two folders can run side by side.
set -euo pipefail

why_not() {
  [ "$(id -u)" = 0 ] || { echo "not root: slurmd and munged run as root"; return; }
  for bin in slurmctld slurmd munged sbatch; do
    command -v "$bin" >/dev/null || [ -x "/usr/sbin/$bin" ] || { echo "$bin missing: apt-get install --no-install-recommends slurmctld slurmd munge slurm-client"; return; }
  done
}

free_port() {
  python3 -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])'
}

start() {
  local dir cpus host ctld_port d_port
  dir="$(mkdir -p "$1" && cd "$1" && pwd)"
  cpus="${2:-$(nproc)}"
  host="$(hostname -s)"
  ctld_port="$(free_port)"
  d_port="$(free_port)"
  mkdir -p "$dir/state" "$dir/spool" "$dir/log" "$dir/munge"
  chmod 700 "$dir/munge"
  [ -f "$dir/munge/munge.key" ] || { head -c 1024 /dev/urandom > "$dir/munge/munge.key"; chmod 400 "$dir/munge/munge.key"; }
  /usr/sbin/munged --force --key-file "$dir/munge/munge.key" --socket "$dir/munge/socket" \
    --pid-file "$dir/munge/munged.pid" --log-file "$dir/log/munged.log" --seed-file "$dir/munge/seed"
  cat > "$dir/slurm.conf" <<EOF
ClusterName=depthgen-test
SlurmctldHost=$host
SlurmctldPort=$ctld_port
SlurmdPort=$d_port
SlurmUser=root
SlurmdUser=root
AuthType=auth/munge
AuthInfo=socket=$dir/munge/socket
CredType=cred/munge
StateSaveLocation=$dir/state
SlurmdSpoolDir=$dir/spool
SlurmctldPidFile=$dir/slurmctld.pid
SlurmdPidFile=$dir/slurmd.pid
SlurmctldLogFile=$dir/log/slurmctld.log
SlurmdLogFile=$dir/log/slurmd.log
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
JobCompType=jobcomp/none
SchedulerType=sched/backfill
SelectType=select/cons_tres
SelectTypeParameters=CR_CPU
MpiDefault=none
ReturnToService=2
MinJobAge=600
KillWait=5
NodeName=$host CPUs=$cpus State=UNKNOWN
PartitionName=debug Nodes=ALL Default=YES MaxTime=INFINITE State=UP
EOF
  export SLURM_CONF="$dir/slurm.conf"
  /usr/sbin/slurmctld -f "$dir/slurm.conf" -i
  /usr/sbin/slurmd -f "$dir/slurm.conf"
  for _ in $(seq 1 60); do
    if sinfo -h -o %t 2>/dev/null | grep -qx idle; then
      echo "export SLURM_CONF=$dir/slurm.conf"
      return 0
    fi
    sleep 0.5
  done
  echo "the node did not become idle in 30 s; logs in $dir/log" >&2
  sinfo -N -l >&2 || true
  return 1
}

stop() {
  local dir="$1"
  for pid_file in "$dir/slurmd.pid" "$dir/slurmctld.pid" "$dir/munge/munged.pid"; do
    if [ -f "$pid_file" ]; then
      kill "$(cat "$pid_file")" 2>/dev/null || true
    fi
  done
  # Wait for them to go (a stopped slurmd's ports are free again).
  for pid_file in "$dir/slurmd.pid" "$dir/slurmctld.pid" "$dir/munge/munged.pid"; do
    [ -f "$pid_file" ] || continue
    local pid
    pid="$(cat "$pid_file")"
    for _ in $(seq 1 50); do kill -0 "$pid" 2>/dev/null || break; sleep 0.1; done
  done
}

case "${1:-}" in
  start) start "$2" "${3:-}" ;;
  stop) stop "$2" ;;
  check) reason="$(why_not)"; [ -z "$reason" ] || { echo "$reason"; exit 1; } ;;
  *) sed -n '2,10p' "$0" >&2; exit 2 ;;
esac
