"""pdx's AdamW: the trajectory of torch's AdamW under the same schedule, a resumable state, no torch._dynamo."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
import torch

from pipelines.errors import PdxError
from pipelines.learning.optim import AdamW, cosine, warmup_cosine


def _model(seed: int) -> torch.nn.Module:
    torch.manual_seed(seed)
    return torch.nn.Sequential(torch.nn.Linear(5, 7), torch.nn.Tanh(), torch.nn.Linear(7, 2))


def _loss(model: torch.nn.Module, k: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(k)
    x, y = torch.randn(16, 5, generator=g), torch.randn(16, 2, generator=g)
    return ((model(x) - y) ** 2).mean()


def test_schedules_known_values() -> None:
    f = warmup_cosine(4, 12)
    assert [f(s) for s in range(4)] == pytest.approx([0.25, 0.5, 0.75, 1.0])
    assert f(8) == pytest.approx(0.5) and f(12) == pytest.approx(0.0) and f(50) == pytest.approx(0.0)
    c = cosine(10)
    assert c(0) == 1.0 and c(5) == pytest.approx(0.5) and c(10) == pytest.approx(0.0) and c(11) == pytest.approx(0.0)


def test_adamw_follows_torch_adamw_under_a_warmup_cosine_schedule() -> None:
    ours_model, ref_model = _model(0), _model(0)
    schedule = warmup_cosine(3, 20)
    ours = AdamW(ours_model.parameters(), 3e-2, 1e-2, betas=(0.95, 0.999), schedule=schedule)
    ref = torch.optim.AdamW(ref_model.parameters(), lr=3e-2, weight_decay=1e-2, betas=(0.95, 0.999))
    sched = torch.optim.lr_scheduler.LambdaLR(ref, schedule)
    for k in range(20):
        assert ours.lr == pytest.approx(sched.get_last_lr()[0])
        for model, opt in ((ours_model, ours), (ref_model, ref)):
            opt.zero_grad()
            _loss(model, k).backward()
            opt.step()
        sched.step()
    moved = 0.0
    for a, b, start in zip(ours_model.parameters(), ref_model.parameters(), _model(0).parameters(), strict=True):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)
        moved = max(moved, float((a - start).detach().abs().max()))
    assert moved > 0.05  # the parameters did move: the comparison is not of two untouched models


def test_adamw_leaves_parameters_without_gradient_alone() -> None:
    model = _model(1)
    frozen = model[2].weight.detach().clone()
    model[2].weight.requires_grad_(False)
    opt = AdamW(model.parameters(), 1e-2, 0.1)
    _loss(model, 0).backward()
    opt.step()
    torch.testing.assert_close(model[2].weight, frozen, rtol=0, atol=0)
    assert float(opt.steps[0]) == 1.0 and float(opt.steps[2]) == 0.0


def test_adamw_resumed_from_its_state_continues_as_if_never_stopped() -> None:
    straight, resumed = _model(2), _model(2)
    a = AdamW(straight.parameters(), 1e-2, 1e-3, schedule=cosine(8))
    b = AdamW(resumed.parameters(), 1e-2, 1e-3, schedule=cosine(8))
    for k in range(8):
        if k == 4:  # a new optimiser from b's state, as --resume builds one from the checkpoint
            state = b.state_dict()
            b = AdamW(resumed.parameters(), 1e-2, 1e-3, schedule=cosine(8))
            b.load_state_dict(state)
            assert b.count == 4 and b.lr == pytest.approx(a.lr)
        for model, opt in ((straight, a), (resumed, b)):
            opt.zero_grad()
            _loss(model, k).backward()
            opt.step()
    for p, q in zip(straight.parameters(), resumed.parameters(), strict=True):
        torch.testing.assert_close(p, q, rtol=1e-6, atol=1e-7)


def test_adamw_refuses_a_torch_optim_state_and_another_models_state() -> None:
    model = _model(3)
    old = torch.optim.AdamW(model.parameters(), lr=1e-3).state_dict()
    opt = AdamW(model.parameters(), 1e-3, 0.0)
    with pytest.raises(PdxError, match="older pdx.*without --resume"):
        opt.load_state_dict(old)
    other = AdamW(torch.nn.Linear(3, 3).parameters(), 1e-3, 0.0)
    with pytest.raises(PdxError, match="other parameters"):
        opt.load_state_dict(other.state_dict())


def test_building_and_stepping_it_imports_no_torch_dynamo() -> None:
    code = (
        "import sys, torch\n"
        "from pipelines.learning.optim import AdamW\n"
        "m = torch.nn.Linear(3, 2)\n"
        "opt = AdamW(m.parameters(), 1e-3, 0.0)\n"
        "m(torch.ones(4, 3)).sum().backward(); opt.step()\n"
        "print('torch._dynamo' in sys.modules)\n"
    )
    root = Path(__file__).resolve().parents[1]
    done = subprocess.run([sys.executable, "-c", code], cwd=root, capture_output=True, text=True, check=True)
    assert done.stdout.strip() == "False"
