"""Training on several processes with PyTorch's DistributedDataParallel (``torchrun … -m fite train|template``).

Every rank holds the whole model and every subject's features, takes its slice of each global batch
(the single-process batch order, split evenly), and DDP averages the gradients, so the update equals
the single process's with the same global batch. Batch normalisation is the one place where ranks
must see each other's samples: :class:`CrossRankBatchNorm` normalises with the statistics of the
global batch (two all-reduces forward, one backward), as one process would. Rank 0 alone writes.

The process group comes from torchrun's environment (``RANK``, ``WORLD_SIZE``, ``MASTER_ADDR``,
``MASTER_PORT``, or its c10d rendezvous): nothing assumes one machine. Backend: ``gloo`` on the CPU,
``nccl`` on CUDA. ``FITE_DIST_TIMEOUT`` (seconds, default 300) bounds every collective, so a rank
that died makes the others stop with a message instead of hanging.
"""

from __future__ import annotations

import datetime
import os
from dataclasses import dataclass

import torch
import torch.distributed as dist
from torch import Tensor, nn

from fite.errors import ConfigError, FiteError

__all__ = ["DistContext", "from_env", "exit_group", "leave_together", "CrossRankBatchNorm", "convert_batchnorm", "RankFailed",
           "local_slice", "mean_across", "wrap_networks"]

TIMEOUT_ENV = "FITE_DIST_TIMEOUT"
DEFAULT_TIMEOUT_S = 300.0


class RankFailed(FiteError):
    """A collective timed out or a peer disappeared (another rank died); the run stays resumable."""


@dataclass(frozen=True)
class DistContext:
    """This process's place in the group."""

    rank: int
    world: int
    local_rank: int
    backend: str

    @property
    def is_main(self) -> bool:
        return self.rank == 0


def _timeout() -> datetime.timedelta:
    raw = os.environ.get(TIMEOUT_ENV, "")
    try:
        secs = float(raw) if raw else DEFAULT_TIMEOUT_S
    except ValueError:
        raise ConfigError(f"${TIMEOUT_ENV}={raw!r}: expected seconds") from None
    if secs <= 0:
        raise ConfigError(f"${TIMEOUT_ENV}={raw!r}: expected a positive number of seconds")
    return datetime.timedelta(seconds=secs)


def from_env(device: str = "cpu") -> DistContext | None:
    """The process group torchrun describes in the environment, initialised once; None for one process."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return None
    backend = "nccl" if str(device).startswith("cuda") else "gloo"
    if not dist.is_initialized():
        dist.init_process_group(backend=backend, timeout=_timeout())
    return DistContext(dist.get_rank(), dist.get_world_size(), int(os.environ.get("LOCAL_RANK", "0")), backend)


EXIT_WAIT = datetime.timedelta(days=1)
"""How long the other ranks wait at the end for rank 0's writing (a template's extraction can take
longer than the collective timeout)."""


def exit_group() -> dist.ProcessGroup:
    """A gloo group for :func:`leave_together`, made by every rank before the work (it is collective)."""
    return dist.new_group(backend="gloo", timeout=EXIT_WAIT)


def leave_together(group: dist.ProcessGroup) -> None:
    """Wait for every rank, then tear the process group down: a rank that exits while rank 0 still
    works can abort in gloo ("terminate called without an active exception")."""
    dist.barrier(group=group)
    dist.destroy_process_group()


def local_slice(batch: list, ctx: DistContext | None) -> list:
    """This rank's equal share of a global batch (all of it for one process)."""
    if ctx is None:
        return batch
    if len(batch) % ctx.world:
        raise ConfigError(f"batch_size {len(batch)}: not divisible by the {ctx.world} ranks; use a multiple of "
                          f"{ctx.world} (--set batch_size=...), so every rank takes the same share")
    per = len(batch) // ctx.world
    return batch[ctx.rank * per:(ctx.rank + 1) * per]


def _all_reduce(t: Tensor) -> Tensor:
    try:
        dist.all_reduce(t)
    except RuntimeError as e:
        raise RankFailed(f"rank {dist.get_rank()}: a collective failed ({str(e).splitlines()[0][:160]}); "
                         "another rank probably died. Resume with --resume") from e
    return t


def mean_across(values: Tensor, ctx: DistContext | None) -> Tensor:
    """The mean over ranks of a tensor (identity for one process)."""
    if ctx is None:
        return values
    return _all_reduce(values.detach().clone()) / ctx.world


class _GlobalBatchNorm(torch.autograd.Function):
    """Batch norm with the statistics of the samples of every rank (two-pass mean and variance)."""

    @staticmethod
    def forward(ctx, x: Tensor, weight: Tensor | None, bias: Tensor | None, eps: float):
        dims = [d for d in range(x.dim()) if d != 1]
        shape = [1, -1] + [1] * (x.dim() - 2)
        count = torch.tensor([x.numel() / x.shape[1]], dtype=x.dtype, device=x.device)
        stats = _all_reduce(torch.cat([x.sum(dims), count]))
        n = stats[-1]
        mean = stats[:-1] / n
        centred = x - mean.view(shape)
        var = _all_reduce(centred.square().sum(dims)) / n
        inv_std = torch.rsqrt(var + eps)
        xhat = centred * inv_std.view(shape)
        ctx.save_for_backward(xhat, inv_std, weight)
        ctx.dims, ctx.shape, ctx.n = dims, shape, n
        y = xhat if weight is None else xhat * weight.view(shape) + bias.view(shape)
        ctx.mark_non_differentiable(mean, var, n)
        return y, mean, var, n

    @staticmethod
    def backward(ctx, grad_y: Tensor, _gm, _gv, _gn):
        xhat, inv_std, weight = ctx.saved_tensors
        dims, shape, n = ctx.dims, ctx.shape, ctx.n
        local_dy = grad_y.sum(dims)
        local_dy_xhat = (grad_y * xhat).sum(dims)
        both = _all_reduce(torch.cat([local_dy, local_dy_xhat]))
        sum_dy, sum_dy_xhat = both.chunk(2)
        scale = inv_std if weight is None else inv_std * weight
        grad_x = (grad_y - (sum_dy / n).view(shape) - xhat * (sum_dy_xhat / n).view(shape)) * scale.view(shape)
        if weight is None:
            return grad_x, None, None, None
        return grad_x, local_dy_xhat, local_dy, None  # local: DDP averages parameter gradients over ranks


class CrossRankBatchNorm(nn.modules.batchnorm._BatchNorm):
    """BatchNorm1d/2d whose training statistics are those of the global batch across ranks; evaluation
    (running statistics) is the ordinary one. Running statistics update as one process's would."""

    def _check_input_dim(self, x: Tensor) -> None:
        if x.dim() < 2:
            raise ValueError(f"CrossRankBatchNorm: expected at least 2-D input; got {x.dim()}-D")

    def forward(self, x: Tensor) -> Tensor:
        if not self.training or not dist.is_initialized():
            return super().forward(x)
        y, mean, var, n = _GlobalBatchNorm.apply(x, self.weight, self.bias, self.eps)
        if self.track_running_stats:
            with torch.no_grad():
                self.num_batches_tracked += 1
                m = self.momentum if self.momentum is not None else 1.0 / float(self.num_batches_tracked)
                self.running_mean.mul_(1 - m).add_(mean.detach(), alpha=m)
                self.running_var.mul_(1 - m).add_(var.detach() * n / (n - 1), alpha=m)
        return y


def convert_batchnorm(module: nn.Module) -> nn.Module:
    """Replace every BatchNorm1d/2d of ``module`` in place by a CrossRankBatchNorm with the same
    parameters and buffers (state-dict keys unchanged, so checkpoints stay interchangeable)."""
    for name, child in module.named_children():
        if isinstance(child, (nn.BatchNorm1d, nn.BatchNorm2d)):
            new = CrossRankBatchNorm(child.num_features, child.eps, child.momentum, child.affine,
                                     child.track_running_stats)
            new.load_state_dict(child.state_dict())
            new.train(child.training)
            setattr(module, name, new)
        else:
            convert_batchnorm(child)
    return module


class _Networks(nn.Module):
    """The networks and the features as one module, so DDP averages the gradients of both."""

    def __init__(self, model: nn.Module, features: nn.Module) -> None:
        super().__init__()
        self.model, self.features = model, features

    def forward(self, posmaps: Tensor, grid: Tensor, ids: Tensor, p: Tensor, M: Tensor):
        g = self.features(ids)
        return self.model(posmaps, grid, g, p, M), g


def wrap_networks(model: nn.Module, features: nn.Module, ctx: DistContext, *, unused: bool = False) -> nn.Module:
    """``forward(posmaps, grid, ids, p, M) → (output, g)`` under DDP (``unused``: some parameters take no
    part in the forward, e.g. the published U-Net wiring's idle block)."""
    from torch.nn.parallel import DistributedDataParallel

    device_ids = [ctx.local_rank] if ctx.backend == "nccl" else None
    return DistributedDataParallel(_Networks(model, features), device_ids=device_ids, forward_sync_buffers=False,
                                   find_unused_parameters=unused)
