"""The torch training helpers of SALiT and SALaT: sessions, the training loop, weights."""

from __future__ import annotations

import copy
import subprocess
import sys

import numpy as np
import pytest
import torch

from salat_service.errors import InputError
from salat_service.models import Progress
from salat_service.models.training import (
    load_module_arrays,
    module_arrays,
    restart_seed,
    run_axes,
    stack_runs,
    tagged_progress,
    torch_dtype,
    torch_session,
    train,
    unstack_runs,
)


def test_restart_seeds_never_repeat_across_seeds() -> None:
    assert restart_seed(4, 0) == 4
    assert len({restart_seed(s, r) for s in range(5) for r in range(4)}) == 20


def test_a_session_seeds_torch_and_restores_its_threads_and_generator() -> None:
    threads = torch.get_num_threads()
    outside = torch.random.get_rng_state()
    with torch_session(1, 3):
        assert torch.get_num_threads() == 1
        first = torch.rand(4)
    with torch_session(1, 3):
        again = torch.rand(4)
    with torch_session(1, 4):
        other = torch.rand(4)
    assert torch.get_num_threads() == threads
    assert torch.equal(torch.random.get_rng_state(), outside)
    assert torch.equal(first, again) and not torch.equal(first, other)


def test_training_minimises_the_loss_and_reports_progress() -> None:
    w = torch.nn.Parameter(torch.tensor([3.0, -2.0]))
    events: list[Progress] = []
    final = train(
        [w],
        lambda: (w - 1.0).pow(2).sum(),
        epochs=500,
        lr=0.1,
        patience=500,
        tol=0.0,
        stage="toy",
        progress=events.append,
    )
    assert final.shape == (1,) and final[0] < 1e-3
    torch.testing.assert_close(w.detach(), torch.tensor([1.0, 1.0]), atol=0.05, rtol=0.0)
    assert [e.step for e in events] == list(range(5, 501, 5))  # every epochs // 100
    assert all(e.stage == "toy" and e.total == 500 for e in events)
    assert events[-1].loss == final[0]


def test_training_stops_after_patience_epochs_without_progress() -> None:
    w = torch.nn.Parameter(torch.zeros(1))
    events: list[Progress] = []

    def flat() -> torch.Tensor:
        return 0.0 * w.sum() + 1.0

    train(
        [w], flat, epochs=1000, lr=0.1, patience=7, tol=1e-4, stage="flat", progress=events.append
    )
    assert events[-1].step == 8  # the first epoch sets the best, seven more without progress


def test_a_diverging_loss_names_the_stage_and_epoch() -> None:
    w = torch.nn.Parameter(torch.ones(1))
    losses = iter([1.0, 2.0, float("nan")])

    def loss() -> torch.Tensor:
        return w.sum() * next(losses)

    with pytest.raises(InputError, match="joint training diverged at epoch 3"):
        train(
            [w],
            loss,
            epochs=10,
            lr=0.1,
            patience=10,
            tol=0.0,
            stage="joint",
            progress=lambda _: None,
        )


def test_tagged_progress_appends_the_tag_to_the_stage() -> None:
    events: list[Progress] = []
    tagged_progress(events.append, "[2/3]")(Progress("flow", 4, 10, 0.5))
    assert events == [Progress("flow[2/3]", 4, 10, 0.5)]


def test_module_weights_round_trip_through_named_arrays() -> None:
    torch.manual_seed(0)
    net = torch.nn.Linear(3, 2).to(torch_dtype("float64"))
    arrays = module_arrays("head", net)
    assert sorted(arrays) == ["head.bias", "head.weight"]
    assert arrays["head.weight"].dtype == np.float64
    copy = torch.nn.Linear(3, 2).double()
    load_module_arrays("head", copy, {**arrays, "other.weight": np.zeros(1)})
    x = torch.randn(5, 3, dtype=torch.float64)
    torch.testing.assert_close(copy(x), net(x), rtol=0.0, atol=0.0)
    with pytest.raises(KeyError, match="bias"):
        load_module_arrays("head", copy, {"head.weight": arrays["head.weight"]})


def _quadratic_runs(start: torch.Tensor, target: torch.Tensor) -> tuple[torch.nn.Parameter, ...]:
    """Runs whose loss is `|w_r − target_r|²` each (one row per run), and their loss."""
    w = torch.nn.Parameter(start.clone())
    return w, lambda: (w - target).pow(2).sum(dim=-1)  # type: ignore[return-value]


def test_runs_trained_together_end_as_each_alone() -> None:
    # Run 1 starts at its optimum and stops after `patience` epochs; run 0 trains on.
    start = torch.tensor([[3.0, -2.0], [1.0, 1.0]])
    target = torch.tensor([[1.0, 1.0], [1.0, 1.0]])
    settings = {"epochs": 300, "lr": 0.1, "patience": 5, "tol": 1e-3, "stage": "toy"}
    w, loss = _quadratic_runs(start, target)
    events: list[Progress] = []
    final = train([w], loss, progress=events.append, run_axes=[0], **settings)
    alone = []
    for r in range(2):
        w_r, loss_r = _quadratic_runs(start[r : r + 1], target[r : r + 1])
        alone.append(train([w_r], loss_r, progress=lambda _: None, **settings))
        # Adam is elementwise and the stopped run's weights are put back: bit-identical.
        torch.testing.assert_close(w.detach()[r], w_r.detach()[0], atol=0.0, rtol=0.0)
    np.testing.assert_array_equal(final, np.concatenate(alone))
    assert events[-1].step > 6  # run 0 went on after run 1 stopped at epoch 6


def test_a_stopped_run_leaves_the_batch_and_each_run_ends_as_alone() -> None:
    # Three runs; the middle one starts at its optimum and stops first, then leaves the
    # batch: the loss is computed for the other two only, and Adam goes on with their
    # moments. Every run ends bit for bit as it trains alone (the problem is elementwise).
    start = torch.tensor([[3.0, -2.0], [1.0, 1.0], [-4.0, 5.0]])
    target = torch.ones(3, 2)
    settings = {"epochs": 300, "lr": 0.1, "patience": 5, "tol": 1e-3, "stage": "toy"}
    w = torch.nn.Parameter(start.clone())
    rows = [0, 1, 2]  # the runs the weights hold, as `narrow` says
    sizes: list[int] = []

    def loss() -> torch.Tensor:
        sizes.append(len(w))
        return (w - target[rows]).pow(2).sum(dim=-1)

    def narrow(batch: list[int]) -> None:
        rows[:] = batch

    final = train([w], loss, progress=lambda _: None, run_axes=[0], narrow=narrow, **settings)
    assert sizes[0] == 3 and sizes[-1] < 3 and sizes == sorted(sizes, reverse=True)
    assert rows == [0, 1, 2] and w.shape == (3, 2)  # every run again at the end
    for r in range(3):
        w_r, loss_r = _quadratic_runs(start[r : r + 1], target[r : r + 1])
        alone = train([w_r], loss_r, progress=lambda _: None, **settings)
        torch.testing.assert_close(w.detach()[r], w_r.detach()[0], atol=0.0, rtol=0.0)
        assert final[r] == alone[0]


def test_stacked_runs_train_their_own_weights() -> None:
    torch.manual_seed(0)
    nets = [torch.nn.Linear(3, 2) for _ in range(2)]
    axes = {"weight": 0, "bias": 0}
    stacked = stack_runs(nets, axes)
    assert stacked.weight.shape == (4, 3) and stacked.bias.shape == (4,)
    assert run_axes(stacked, axes) == [0, 0]
    with torch.no_grad():
        stacked.weight.mul_(2.0)
    unstack_runs(stacked, nets, axes)
    torch.testing.assert_close(torch.cat([n.weight for n in nets]), stacked.weight)


# Run in a fresh process: the setting is process-wide and other tests' fits have made it.
_FAULTS_PER_EPOCH = """
import resource, sys, torch
from salat_service.models.flows import RecurrentRealNVP
from salat_service.models.prior import GPPrior
from salat_service.models.training import keep_freed_memory

torch.set_num_threads(1)
flow, prior = RecurrentRealNVP(9, 2, 20, n_steps=30), GPPrior(30)
y = torch.randn(50, 9, 30, 2).cumsum(dim=2)
opt = torch.optim.Adam(flow.parameters())

def faults_per_epoch(epochs=3):
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    for _ in range(epochs):
        opt.zero_grad()
        z, logdet = flow(y)
        (-(prior.log_prob(z.double()) + logdet).mean()).backward()
        opt.step()
    return (resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before) / epochs

faults_per_epoch()  # warm-up: first allocations
default = faults_per_epoch()
took = keep_freed_memory()
faults_per_epoch()  # the heap grows to the epoch's peak once
print(default, faults_per_epoch(), took)
"""


def test_kept_freed_memory_spares_a_flow_epoch_its_page_faults() -> None:
    out = subprocess.run(
        [sys.executable, "-c", _FAULTS_PER_EPOCH], capture_output=True, text=True, check=True
    ).stdout.split()
    default, kept, took = float(out[0]), float(out[1]), out[2]
    assert took == "True"  # glibc, as on every machine this runs on
    assert default > 1000  # the buffers of every epoch come from the kernel anew
    assert kept < default / 4


def test_training_updates_are_torch_adam_with_cosine_decay_bit_for_bit() -> None:
    torch.manual_seed(0)
    # The last layer's bias reaches the loss every third epoch only: no gradient otherwise.
    net = torch.nn.Sequential(torch.nn.Linear(3, 8), torch.nn.Tanh(), torch.nn.Linear(8, 2))
    ref = copy.deepcopy(net)
    x, y = torch.randn(16, 3), torch.randn(16, 2)
    epochs, lr = 40, 0.05

    def loss_of(model: torch.nn.Module, epoch: int) -> torch.Tensor:
        out = x @ model[0].weight.T + model[0].bias
        out = torch.tanh(out) @ model[2].weight.T
        if epoch % 3 == 0:
            out = out + model[2].bias
        return (out - y).pow(2).mean()

    calls = iter(range(epochs))
    train(
        list(net.parameters()),
        lambda: loss_of(net, next(calls)),
        epochs=epochs,
        lr=lr,
        patience=epochs,
        tol=0.0,
        stage="toy",
        progress=lambda _: None,
    )
    opt = torch.optim.Adam(ref.parameters(), lr=lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=epochs, eta_min=0.01 * lr)
    for epoch in range(epochs):
        opt.zero_grad()
        loss_of(ref, epoch).backward()
        opt.step()
        sched.step()
    for ours, theirs in zip(net.parameters(), ref.parameters(), strict=True):
        assert torch.equal(ours, theirs)


def test_training_does_not_import_torch_dynamo() -> None:
    # torch.optim's optimizers import torch._dynamo, seconds in every training process.
    script = (
        "import sys, torch\n"
        "from salat_service.models.training import train\n"
        "w = torch.nn.Parameter(torch.ones(2))\n"
        "train([w], lambda: w.pow(2).sum(), epochs=3, lr=0.1, patience=3, tol=0.0,\n"
        "      stage='toy', progress=lambda _: None)\n"
        "print('torch._dynamo' in sys.modules)\n"
    )
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
