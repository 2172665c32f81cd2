"""The reachability check on trajectories and the guidance hook's gradient (synthetic)."""

from __future__ import annotations

import math

import pytest
import torch

from model.reach.field import ReachField
from model.reach.guidance import (
    feasibility_hard,
    make_guidance,
    select_sets,
    soft_log_feasibility,
    transition_values,
)
from tests.reach.conftest import CHUNK, DT

N_BITS = 2 * CHUNK  # the test decoder reads one (dx, dy) pair per step from the bits


def _walk(n: int, speed: float, start=(0.0, 0.0), heading=0.0) -> torch.Tensor:
    """n points of a straight walk, dt apart: (n, 2)."""
    t = torch.arange(n, dtype=torch.float32) * DT * speed
    return torch.stack([start[0] + t * math.cos(heading), start[1] + t * math.sin(heading)], -1)


def _linear_decoder(history: torch.Tensor):
    """bits (B, tau, 2C) -> points (B, tau*C, 2): each bit pair is a step's displacement (0.25 m per unit).

    A fixed linear map, so the test does not depend on the codec.
    """
    last = history[:, -1:]

    def decode(a: torch.Tensor) -> torch.Tensor:
        disp = 0.25 * a.reshape(a.shape[0], -1, 2)
        return last + torch.cumsum(disp, dim=1)

    return decode


@pytest.fixture()
def field(small_cache) -> ReachField:
    return ReachField(small_cache)


def test_straight_walk_passes_and_a_jump_fails(field):
    pts = _walk(8 + 3 * CHUNK, 0.8).unsqueeze(0).repeat(2, 1, 1)
    pts[1, 8 + CHUNK + 1:] += torch.tensor([1.5, 0.0])  # a 1.5 m jump inside chunk 2
    hist, fut = pts[:, :8], pts[:, 8:]
    sets = select_sets(field, hist, 0.3)
    feas = feasibility_hard(field, hist, fut, sets, CHUNK)
    assert feas[0] == 1.0
    assert 0.0 < feas[1] < 1.0
    v, valid = transition_values(field, hist, fut, sets, CHUNK)
    assert v.shape == (2, 3, CHUNK) and valid.all()
    assert (soft_log_feasibility(field, hist, fut, sets, CHUNK, 0.1) <= 0).all()


def test_history_without_velocity_is_not_checked(field):
    pts = _walk(2 + CHUNK, 0.8).unsqueeze(0)
    hist, fut = pts[:, :2], pts[:, 2:]  # two history points: only p_0 has a velocity
    _, valid = transition_values(field, hist, fut, torch.tensor([0]), CHUNK)
    assert valid[0, 0].tolist() == [True] + [False] * (CHUNK - 1)
    padded = torch.cat([hist[:, :1].repeat(1, 4, 1), hist], 1)  # left padding, declared invalid
    _, valid_pad = transition_values(field, padded, fut, torch.tensor([0]), CHUNK, torch.tensor([2]))
    assert torch.equal(valid, valid_pad)
    assert feasibility_hard(field, hist, fut, torch.tensor([0]), CHUNK).item() == 1.0


def test_sets_follow_the_fastest_history_step(field):
    hist = torch.stack([_walk(8, 0.5), _walk(8, 1.5), _walk(8, 4.0)])
    assert select_sets(field, hist, 0.3).tolist() == [0, 1, 1]  # sets v_max = 1.0, 2.0; the largest otherwise
    lengths = torch.tensor([8, 8, 2])
    hist[2, :6] = hist[2, 6]  # only the last two points are real; the padding is not counted
    assert select_sets(field, hist, 0.3, lengths)[2].item() == 1


def _infeasible_bits(batch: int) -> torch.Tensor:
    """Walk at 0.8 m/s, then reverse at full speed in chunk 2: (B, 3, 2C) bits."""
    a = torch.zeros(batch, 3, CHUNK, 2)
    a[..., 0] = 0.8 * DT / 0.25
    a[:, 1, :, 0] = -1.0 * DT / 0.25
    noise = 0.05 * torch.randn(a.shape, generator=torch.Generator().manual_seed(0))
    return (a + noise).reshape(batch, 3, N_BITS)


def test_guidance_step_raises_feasibility(field):
    b = 4
    hist = _walk(8, 0.8).unsqueeze(0).repeat(b, 1, 1)
    sets = torch.zeros(b, dtype=torch.long)
    decode = _linear_decoder(hist)
    hook = make_guidance(field, decode, hist, sets, scale=1.0, chunk_steps=CHUNK, softness=0.1)
    a = _infeasible_bits(b)

    def soft(x):
        return soft_log_feasibility(field, hist, decode(x), sets, CHUNK, 0.1)

    def hard(x):
        return feasibility_hard(field, hist, decode(x), sets, CHUNK)

    soft0, hard0 = soft(a), hard(a)
    assert (hard0 < 1).all()
    g = hook(a, 5)
    assert g.shape == a.shape and not g.requires_grad
    eta = 1e-3
    assert (soft(a + eta * g) > soft0).all()  # one small step up the gradient
    for _ in range(60):  # a few normalised steps reach the feasible set
        g = hook(a, 0)
        a = a + 0.05 * g / g.flatten(1).norm(dim=1).clamp_min(1e-12).view(-1, 1, 1)
    assert (hard(a) > hard0).all()
    assert (soft(a) > soft0).all()


def test_hook_matches_autograd_and_leaves_no_graph(field):
    hist = _walk(8, 0.8).unsqueeze(0).repeat(2, 1, 1)
    sets = torch.zeros(2, dtype=torch.long)
    decode = _linear_decoder(hist)
    a = _infeasible_bits(2)
    hook = make_guidance(field, decode, hist, sets, scale=2.5, chunk_steps=CHUNK, softness=0.1)
    ref = a.clone().requires_grad_(True)
    soft_log_feasibility(field, hist, decode(ref), sets, CHUNK, 0.1).sum().backward()
    with torch.no_grad():
        g_nograd = hook(a, 3)
    with torch.inference_mode():
        g_inf = hook(a.clone(), 3)
    torch.testing.assert_close(g_nograd, 2.5 * ref.grad)
    torch.testing.assert_close(g_inf, g_nograd)
    assert g_nograd.grad_fn is None and a.grad is None


def test_the_compiled_check_reads_the_values_torch_computes(field):
    """The compiled kernel behind ``feasibility_hard`` gives ``transition_values``' values to float rounding, on
    walks of every speed and set, padded and short histories, still points and U-turns, and every token count."""
    from model.reach.guidance import _kernel

    gen = torch.Generator().manual_seed(0)
    b, keep = 300, 8
    steps = torch.randn(b, keep + 3 * CHUNK, 2, generator=gen) * 0.3 + torch.tensor([0.4, 0.0])
    steps[::7] *= 0.0  # people who stand still
    steps[1::7, keep:] *= -1.0  # and who turn back
    steps *= torch.rand(b, 1, 1, generator=gen) * 3.0  # from a stroll to a run
    pts = torch.cumsum(steps, 1) + torch.randn(b, 1, 2, generator=gen) * 5.0
    lengths = torch.randint(1, keep + 1, (b,), generator=gen)
    first = keep - lengths
    hist = pts[:, :keep].clone()
    for i in range(b):  # left padding with the first real point, as the runtime pads
        hist[i, : first[i]] = hist[i, first[i]]
    sets = select_sets(field, hist, 0.3, lengths)
    checked = 0
    for tau in (1, 2, 3):
        fut = pts[:, keep:keep + tau * CHUNK]
        v_ref, valid_ref = transition_values(field, hist, fut, sets, CHUNK, lengths)
        grids = (field.values.reshape(-1).numpy(), torch.tensor(field.values.shape[3:]).numpy(), field.v_max.numpy(),
                 field.speed_tol.numpy(), field.radius.numpy(), field.extent.numpy(), field.n_v0, field.slices,
                 field.dt)
        v, valid = _kernel().transition_values(hist.numpy(), fut.numpy(), lengths.numpy(), sets.numpy(), tau, CHUNK,
                                               *grids)
        assert (valid == valid_ref.numpy()).all()
        assert abs(v - v_ref.double().numpy())[valid].max() < 1e-5
        near_boundary = (abs(v_ref.double().numpy()) < 1e-5) & valid
        expected = ((v_ref <= 0) | ~valid_ref).all(2).float().mean(1)
        got = feasibility_hard(field, hist, fut, sets, CHUNK, lengths)
        assert got.dtype == torch.float32
        sure = ~near_boundary.any((1, 2))
        assert torch.equal(got[sure], expected[sure])
        assert 0.0 < expected.mean() < 1.0  # both outcomes occur
        checked += int(sure.sum())
    assert checked > 800
