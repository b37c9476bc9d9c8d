#!/usr/bin/env bash
# A one-node SLURM cluster on this machine, for the integration test (scripts/slurm/test-local.sh)
# and for trying the job scripts: munge, then slurmctld and slurmd on localhost, all state under
# one folder. Needs root and Debian's slurm-wlm and munge packages.
#
#   source scripts/slurm/local-cluster.sh start DIR   # exports SLURM_CONF; sinfo works after
#   bash scripts/slurm/local-cluster.sh stop DIR
set -euo pipefail
cmd=${1:?start|stop} dir=${2:?state folder}
mkdir -p "$dir"
dir=$(cd "$dir" && pwd)
export SLURM_CONF=$dir/slurm.conf

# waits for the daemons to exit: they still write their state as they go, and a caller that
# removes the folder at once would race them
stop() {
  local pids="" p
  for p in slurmd slurmctld; do
    [ -f "$dir/$p.pid" ] && pids="$pids $(cat "$dir/$p.pid")"
  done
  for p in $pids; do kill "$p" 2>/dev/null || true; done
  for _ in $(seq 50); do
    local alive=""
    for p in $pids; do kill -0 "$p" 2>/dev/null && alive=1; done
    [ -z "$alive" ] && return 0
    sleep 0.2
  done
  for p in $pids; do kill -9 "$p" 2>/dev/null || true; done
}

if [ "$cmd" = stop ]; then stop; return 0 2>/dev/null || exit 0; fi

for b in munged slurmctld slurmd sbatch; do
  command -v "$b" >/dev/null || { echo "local-cluster: $b missing (apt-get install slurm-wlm munge)" >&2; exit 2; }
done
# munge: the package's key; its run folder owned by munge; one daemon for the machine
if ! munge -n 2>/dev/null | unmunge >/dev/null 2>&1; then
  mkdir -p /run/munge && chown munge:munge /run/munge
  su -s /bin/sh munge -c /usr/sbin/munged
  sleep 1
  munge -n | unmunge >/dev/null || { echo "local-cluster: munge does not work" >&2; exit 2; }
fi
host=$(hostname -s)
mkdir -p "$dir/state" "$dir/spool"
cat > "$SLURM_CONF" <<CONF
ClusterName=adaplan-local
SlurmctldHost=$host
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
SelectType=select/cons_tres
SelectTypeParameters=CR_Core
SlurmUser=root
AuthType=auth/munge
ReturnToService=2
StateSaveLocation=$dir/state
SlurmdSpoolDir=$dir/spool
SlurmctldPidFile=$dir/slurmctld.pid
SlurmdPidFile=$dir/slurmd.pid
SlurmctldLogFile=$dir/slurmctld.log
SlurmdLogFile=$dir/slurmd.log
NodeName=$host CPUs=$(nproc) State=UNKNOWN
PartitionName=debug Nodes=$host Default=YES MaxTime=INFINITE State=UP
CONF
stop
if pgrep -x slurmctld >/dev/null || pgrep -x slurmd >/dev/null; then
  echo "local-cluster: a slurmctld or slurmd of another cluster runs here; stop it first" >&2
  exit 2
fi
slurmctld -c   # -c: a clean start, no jobs from an earlier state
slurmd
for _ in $(seq 60); do
  sinfo -h -o %T 2>/dev/null | grep -qx idle && { echo "local-cluster: $host idle ($SLURM_CONF)" >&2; return 0 2>/dev/null || exit 0; }
  sleep 1
done
echo "local-cluster: the node never came up; logs in $dir" >&2
tail -5 "$dir/slurmctld.log" "$dir/slurmd.log" >&2 || true
exit 1
