#!/bin/bash
# Starts a single-node Slurm cluster on loopback, for the tests: munged, slurmctld, slurmd,
# all in DIR ($1) with ports $2 (slurmctld) and $3 (slurmd). Writes DIR/slurm.conf and the
# daemons' pid files DIR/{munged,slurmctld,slurmd}.pid. Stop them by those pids.
set -euo pipefail
D=$(realpath "$1"); CTLD_PORT=$2; SLURMD_PORT=$3
mkdir -p "$D"/{munge,spool,state,log}
rm -rf "$D"/spool/* "$D"/state/*
[ -f "$D/munge/munge.key" ] || mungekey -c -f -k "$D/munge/munge.key" >/dev/null
chmod 700 "$D/munge"; chmod 400 "$D/munge/munge.key"
munged -f --key-file="$D/munge/munge.key" --socket="$D/munge/munge.socket" \
    --pid-file="$D/munged.pid" --log-file="$D/log/munged.log" --seed-file="$D/munge/seed"
C=$(slurmd -C | head -1)
field() { echo "$C" | grep -o "$1=[0-9]*" | cut -d= -f2; }
MEM=$(field RealMemory)
cat > "$D/slurm.conf" <<CONF
ClusterName=lstest
SlurmctldHost=localhost
SlurmUser=root
SlurmdUser=root
AuthType=auth/munge
AuthInfo=socket=$D/munge/munge.socket
CredType=cred/munge
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
SelectType=select/cons_tres
SelectTypeParameters=CR_Core
SchedulerParameters=batch_sched_delay=0
AccountingStorageType=accounting_storage/none
JobAcctGatherType=jobacct_gather/none
JobCompType=jobcomp/none
StateSaveLocation=$D/state
SlurmdSpoolDir=$D/spool
SlurmctldPidFile=$D/slurmctld.pid
SlurmdPidFile=$D/slurmd.pid
SlurmctldLogFile=$D/log/slurmctld.log
SlurmdLogFile=$D/log/slurmd.log
SlurmctldPort=$CTLD_PORT
SlurmdPort=$SLURMD_PORT
ReturnToService=2
MpiDefault=none
NodeName=localhost NodeAddr=127.0.0.1 Sockets=$(field SocketsPerBoard) CoresPerSocket=$(field CoresPerSocket) ThreadsPerCore=$(field ThreadsPerCore) RealMemory=$((MEM * 8 / 10)) State=UNKNOWN
PartitionName=test Nodes=localhost Default=YES MaxTime=INFINITE State=UP
CONF
export SLURM_CONF="$D/slurm.conf"
slurmctld -c
slurmd -N localhost
for _ in $(seq 1 50); do
  sinfo -h -o %T 2>/dev/null | grep -q idle && exit 0
  sleep 0.2
done
echo "slurm did not come up; see $D/log" >&2
exit 1
