"""The sampling-time network (model.diffusion.inference): the hand-written fp32 forward computes the
module's function, bf16 stays close to it, and a request's result does not depend on its batch."""


import numpy as np
import pytest
import torch
from torch.utils._python_dispatch import TorchDispatchMode

from model.config import PRECISIONS
from model.diffusion import inference
from model.diffusion.inference import (
    DTYPES,
    EXACT_ROWS,
    InferencePolicy,
    bucket_rows,
    native_bf16,
    runnable_precision,
    transformer_forward,
)
from model.engines.policy import PolicyOptions
from model.forecaster import Forecaster, SceneRequest
from tests.model.scenes import forecast_alone_and_batched, straight_walkers


def _inputs(policy, rows, tau, seed=0):
    g = torch.Generator().manual_seed(seed)
    cfg = policy.cfg
    return (torch.randn(rows, cfg.d_model, generator=g), torch.randn(rows, tau, cfg.n_bits, generator=g),
            torch.randint(0, cfg.diffusion_steps, (rows,), generator=g))


@pytest.mark.parametrize("tau", [1, 2, 3])
@pytest.mark.parametrize("rows", [1, 5])
def test_fp32_forward_equals_the_module(tiny_forecaster, tau, rows):
    policy = tiny_forecaster.policy
    net = InferencePolicy(policy, "fp32")
    cond, a_k, k = _inputs(policy, rows, tau)
    feats = torch.randn(rows, policy.cfg.obs_steps, 5 + policy.cfg.context_dim)
    feats[..., -1] = 1.0
    with torch.inference_mode():
        torch.testing.assert_close(net.denoise(cond, a_k, k), policy.denoise(cond, a_k, k), atol=1e-5, rtol=1e-5)
        by_hand = transformer_forward(net.denoiser, cond, a_k, k)  # what bf16 and compile run
        torch.testing.assert_close(by_hand, policy.denoiser(cond, a_k, k), atol=1e-5, rtol=1e-5)
        torch.testing.assert_close(net.encode_history(feats), policy.encode_history(feats), atol=1e-5, rtol=1e-5)


def test_bf16_is_close_to_fp32_and_leaves_the_policy_alone(tiny_forecaster):
    policy = tiny_forecaster.policy
    before = {n: p.clone() for n, p in policy.state_dict().items()}
    net = InferencePolicy(policy, "bf16")
    cond, a_k, k = _inputs(policy, 64, 3)
    with torch.inference_mode():
        ref, out = policy.denoise(cond, a_k, k), net.denoise(cond, a_k, k)
    assert out.dtype == torch.float32 and out.shape == ref.shape
    assert (out - ref).abs().max() < 0.1  # clean bits in [-1, 1]; bf16 keeps ~3 significant digits
    assert net.denoiser.inp.weight.dtype == torch.bfloat16
    for name, p in policy.state_dict().items():  # the copy is cast, the policy is not
        assert p.dtype == before[name].dtype and torch.equal(p, before[name])


def test_every_config_precision_has_a_dtype():
    assert set(PRECISIONS) == set(DTYPES)


def test_unknown_precision_is_refused(tiny_forecaster):
    with pytest.raises(ValueError, match="precision"):
        InferencePolicy(tiny_forecaster.policy, "fp8")


def test_bf16_forecast_does_not_depend_on_the_batch(tiny_checkpoint):
    plain = Forecaster.load(tiny_checkpoint)
    net = InferencePolicy(plain.policy, "bf16")  # the bf16 network itself, whatever this CPU would choose
    fc = plain.with_options(PolicyOptions(network=net))
    assert net.denoiser.inp.weight.dtype == torch.bfloat16
    forecast_alone_and_batched(fc, SceneRequest(straight_walkers(0, 3), 6, 3, 0.0, 11),
                               SceneRequest(straight_walkers(1, 40), 8, 3, 0.0, 12))


def test_bf16_runs_as_fp32_only_without_native_kernels():
    assert runnable_precision("bf16", native=True) == "bf16"
    assert runnable_precision("bf16", native=False) == "fp32"
    assert runnable_precision("fp32", native=True) == runnable_precision("fp32", native=False) == "fp32"
    assert runnable_precision("bf16") == ("bf16" if native_bf16() else "fp32")  # this CPU's own answer
    with pytest.raises(ValueError, match="precision"):
        runnable_precision("fp8")


def test_a_bf16_bundle_on_a_cpu_without_bf16_kernels_serves_the_fp32_network(tiny_checkpoint, monkeypatch,
                                                                            caplog):
    fp32 = Forecaster.load(tiny_checkpoint)
    req = SceneRequest(straight_walkers(2, 4), 6, 3, 0.0, 5)
    expected = fp32.forecast([req])[0]
    monkeypatch.setattr(inference, "native_bf16", lambda: False)  # the CPU probe, not the code under test
    with caplog.at_level("WARNING", logger="reachcast.model"):
        fc = Forecaster.load(tiny_checkpoint, precision="bf16")  # as set-inference --precision bf16
        net = fc.engines["policy"].network
    assert fc.precision == fc.info.precision == "fp32" and net.dtype == torch.float32
    assert any("no bf16 matrix kernels" in r.getMessage() for r in caplog.records)
    got = fc.forecast([req])[0]
    np.testing.assert_array_equal(got.tokens, expected.tokens)
    np.testing.assert_array_equal(got.trajectories, expected.trajectories)
    monkeypatch.setattr(inference, "native_bf16", lambda: True)
    native = fc.with_inference()  # built again, on a CPU that has the kernels
    assert native.precision == native.info.precision == "bf16"
    assert native.engines["policy"].network.dtype == torch.bfloat16


def test_bucket_rows_holds_every_row_with_at_most_a_quarter_more():
    sizes = range(1, 40_000)
    buckets = [bucket_rows(n) for n in sizes]
    assert all(b == n for n, b in zip(sizes, buckets) if n <= EXACT_ROWS)
    assert all(n <= b <= 1.25 * n for n, b in zip(sizes, buckets))
    assert buckets == sorted(buckets) and len(set(buckets)) < 64  # a few dozen shapes for any traffic


class _MatmulRows(TorchDispatchMode):
    """Records the row count of every bf16 matrix product the real network runs."""

    def __init__(self):
        super().__init__()
        self.rows = set()

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        inputs = {torch.ops.aten.linear: 0, torch.ops.aten.addmm: 1, torch.ops.aten.mm: 0,
                  torch.ops.mkldnn._linear_pointwise: 0}  # the packed weights' product
        if func.overloadpacket in inputs and args[inputs[func.overloadpacket]].dtype == torch.bfloat16:
            mat = args[inputs[func.overloadpacket]]
            self.rows.add(mat.reshape(-1, mat.shape[-1]).shape[0])
        return func(*args, **(kwargs or {}))


def test_bf16_network_sees_bucketed_row_counts_and_the_same_answer(tiny_forecaster):
    # oneDNN keeps memory per bf16 matrix shape; requests of every size must reach it as a few shapes.
    policy = tiny_forecaster.policy
    net = InferencePolicy(policy, "bf16")
    cond, a_k, k = _inputs(policy, 300, 2)
    feats = torch.randn(300, policy.cfg.obs_steps, 5 + policy.cfg.context_dim)
    recorder = _MatmulRows()
    with torch.inference_mode(), recorder:
        for b in range(1, 301):
            net.denoise(cond[:b], a_k[:b], k[:b])
            net.encode_history(feats[:b])
    # 8 exact sizes and 4 buckets per octave from 9 to 300 rows (29 in all), each in at most 3 row layouts
    assert recorder.rows and len(recorder.rows) <= 3 * 29
    with torch.inference_mode():  # padding rows never change the real ones
        whole = net.denoise(cond, a_k, k)
        for b in (9, 33, 130):
            torch.testing.assert_close(net.denoise(cond[:b], a_k[:b], k[:b]), whole[:b], atol=2e-2, rtol=0)


@pytest.mark.skipif(not (torch.backends.mkldnn.is_available() and torch.ops.mkldnn._is_mkldnn_bf16_supported()),
                    reason="no oneDNN bf16 kernels: nothing is packed")
@pytest.mark.parametrize("rows", [1, 20, 300])
def test_packed_bf16_weights_give_the_same_bits(tiny_forecaster, rows):
    policy = tiny_forecaster.policy
    packed = InferencePolicy(policy, "bf16")
    assert packed.denoiser.inp.packed_weight is not None
    plain = InferencePolicy(policy, "bf16", pack=False)
    assert getattr(plain.denoiser.inp, "packed_weight", None) is None
    cond, a_k, k = _inputs(policy, rows, 3)
    feats = torch.randn(rows, policy.cfg.obs_steps, 5 + policy.cfg.context_dim)
    feats[..., -1] = 1.0
    with torch.inference_mode():
        assert torch.equal(packed.denoise(cond, a_k, k), plain.denoise(cond, a_k, k))
        assert torch.equal(packed.encode_history(feats), plain.encode_history(feats))
