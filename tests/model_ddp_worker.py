"""Run by tests/test_model_ddp.py under `torchrun --nproc_per_node 2`: the gradients of one global
batch split over the two ranks (DDP, gloo), then three steps of the real trainer."""

import sys
from pathlib import Path

import torch
import torch.distributed as dist
from model_fixtures import tiny_config

from model.data import StepBatchSampler, WindowDataset, load_episodes
from model.modeling_pact import PactModel
from model.training import PactLosses, TrainSettings, train

TERMS = ("state", "action", "odometry", "mapping")


def global_batch(data_dir: str, k: int, batch: int, rank: int = 0, world: int = 1) -> dict:
    data = WindowDataset(load_episodes(data_dir, "train"), k)
    indices = next(iter(StepBatchSampler(len(data), batch, steps=1, seed=0, rank=rank, world=world)))
    return torch.utils.data.default_collate([data[i] for i in indices])


def gradients(data_dir: str, rank: int = 0, world: int = 1) -> dict[str, torch.Tensor]:
    torch.manual_seed(0)
    model = PactModel(tiny_config())
    losses = PactLosses(model, TERMS)
    step = torch.nn.parallel.DistributedDataParallel(losses) if world > 1 else losses
    step(global_batch(data_dir, model.cfg.context_steps, 8, rank, world))["loss"].backward()
    return {n: p.grad.clone() for n, p in model.named_parameters()}


def settings(data_dir: str, out: str) -> TrainSettings:
    return TrainSettings("joint", data_dir, out, steps=3, batch_size=8, workers=0, log_every=1, lr=1e-3)


if __name__ == "__main__":
    data_dir, out = sys.argv[1], Path(sys.argv[2])
    dist.init_process_group("gloo")
    rank, world = dist.get_rank(), dist.get_world_size()
    grads = gradients(data_dir, rank, world)
    if rank == 0:
        torch.save(grads, out / "grads_ddp.pt")
    train(settings(data_dir, str(out / "ddp_run")), tiny_config())
    dist.destroy_process_group()
