# Sourced by every stage job before the stage starts, when named by
#   export BRAINWAM_SLURM_SETUP=/shared/brainwam/site-setup.sh
# Copy this file and adapt it to the cluster.  The job runs the submitter's Python
# (its absolute path), so the virtualenv must be on a filesystem the nodes share.

# module load cuda/12.4 nccl/2.21          # if the site uses environment modules

# NCCL: the interfaces and HCAs of the high-speed fabric (ask the admins or see
# `ip -br link` / `ibv_devices` on a compute node).
export NCCL_SOCKET_IFNAME="${NCCL_SOCKET_IFNAME:-^lo,docker}"
# export NCCL_IB_HCA=mlx5_0,mlx5_1,mlx5_2,mlx5_3
export NCCL_DEBUG="${NCCL_DEBUG:-WARN}"
# Collectives that hang (a dead peer) raise instead of blocking until the time limit.
export TORCH_NCCL_ASYNC_ERROR_HANDLING=1
# How long torchrun waits for its ranks after forwarding SIGTERM/SIGUSR2 before it
# kills them: longer than a collective checkpoint save takes (default 30 s).
export TORCH_ELASTIC_SHUTDOWN_TIMEOUT="${TORCH_ELASTIC_SHUTDOWN_TIMEOUT:-240}"
# Per-rank CPU threads (torchrun sets 1 when unset).
export OMP_NUM_THREADS="${OMP_NUM_THREADS:-8}"
