"""Process-group plumbing for DDP: one process, or torchrun ranks (gloo on CPU, nccl on GPU).

Everything here is the identity in a single process, so the trainer has one code path.
"""

from __future__ import annotations

import json
import os

import torch
import torch.distributed as dist


def resolve_device(device: str) -> torch.device:
    """``auto`` -> cuda if available, else cpu; anything else as given (``cpu``, ``cuda:1``)."""
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(device)


def setup(device: str) -> tuple[int, int, torch.device]:
    """(rank, world_size, device). Initialises the process group when torchrun set RANK/WORLD_SIZE."""
    dev = resolve_device(device)
    if "RANK" not in os.environ or "WORLD_SIZE" not in os.environ:
        return 0, 1, dev
    use_cuda = dev.type == "cuda"
    if not dist.is_initialized():
        dist.init_process_group(backend="nccl" if use_cuda else "gloo")
    rank, world = dist.get_rank(), dist.get_world_size()
    if use_cuda:
        local = int(os.environ.get("LOCAL_RANK", 0))
        torch.cuda.set_device(local)
        return rank, world, torch.device("cuda", local)
    # CPU ranks on one node share its cores: more threads than cores makes OpenMP spin
    # (docs/benchmarks.md, "Behind the code")
    torch.set_num_threads(max(1, (os.cpu_count() or 1) // int(os.environ.get("LOCAL_WORLD_SIZE", world))))
    return rank, world, torch.device("cpu")


def is_ddp() -> bool:
    return dist.is_available() and dist.is_initialized()


def barrier() -> None:
    if is_ddp():
        dist.barrier()


def all_sum(values: list[float]) -> list[float]:
    """Element-wise sum over ranks (identity in one process)."""
    if not is_ddp():
        return list(values)
    t = torch.tensor(values, dtype=torch.float64)
    if dist.get_backend() == "nccl":
        t = t.cuda()
    dist.all_reduce(t)
    return t.cpu().tolist()


def all_gather_json(obj) -> list:
    """Every rank's JSON-able ``obj``, as UTF-8 bytes in tensors (all_gather_object would pickle)."""
    if not is_ddp():
        return [obj]
    dev = torch.device("cuda") if dist.get_backend() == "nccl" else torch.device("cpu")
    data = torch.tensor(list(json.dumps(obj).encode()), dtype=torch.uint8, device=dev)
    sizes = [torch.zeros(1, dtype=torch.int64, device=dev) for _ in range(dist.get_world_size())]
    dist.all_gather(sizes, torch.tensor([len(data)], dtype=torch.int64, device=dev))
    n = max(int(s) for s in sizes)
    bufs = [torch.zeros(n, dtype=torch.uint8, device=dev) for _ in sizes]
    dist.all_gather(bufs, torch.cat([data, torch.zeros(n - len(data), dtype=torch.uint8, device=dev)]))
    return [json.loads(bytes(b[: int(s)].cpu().tolist()).decode()) for b, s in zip(bufs, sizes)]


def shutdown() -> None:
    """Tear down the process group (torchrun runs) so the process exits cleanly."""
    if is_ddp():
        dist.destroy_process_group()
