"""The sampling-time copy of an ``ActionPolicy``: its weights cast once to the inference precision, and
a hand-written forward of the Transformer denoiser for the short, unpadded sequences of sampling.

Why a copy: casting the weights once at load (bf16 for AMX) costs nothing per call, where autocast
casts every weight on every op. Why hand-written: at our sequence length (a prefix and tau <= 6
tokens) nn.TransformerEncoderLayer spends most of its time on attention bookkeeping (the fused path's
qkv transform, head transposes, a softmax over rows of 1 + tau); here attention is a broadcast
product over the few keys. The residual stream, layer norms, attention and the code softmax stay in
fp32; only the matrix products (and the GELU between the two FFN products) run at the precision.
"""

from __future__ import annotations

import copy
import functools
import math

import torch
import torch.nn.functional as F
from torch import nn

from model.config import PRECISIONS
from model.diffusion.denoiser import MLPDenoiser, TransformerDenoiser
from model.diffusion.policy import ActionPolicy, require_code_logits

DTYPES = {"fp32": torch.float32, "bf16": torch.bfloat16}  # one per model.config.PRECISIONS
EXACT_ROWS = 8  # batches up to this size run unpadded; above it, rounded up to a quarter-octave bucket


def bucket_rows(n: int) -> int:
    """The batch size that ``n`` rows are padded to on the reduced-precision path: ``n`` itself up to
    ``EXACT_ROWS``, else the smallest of 2**e * {1, 1.25, 1.5, 1.75} that holds them (at most 25% more rows).

    Why: oneDNN keeps a JIT kernel (and its memory) for every matrix shape it meets in bf16, and does not
    give that memory back. Row counts straight from the requests made the process grow without bound; a
    few dozen buckets bound it.
    """
    if n <= EXACT_ROWS:
        return n
    top = 1 << (n - 1).bit_length()  # the power of two at or above n
    return next(b for b in (top // 2 + top // 8 * q for q in range(1, 5)) if b >= n)


def _pad_rows(x: torch.Tensor, rows: int) -> torch.Tensor:
    """x (B, ...) with zero rows appended up to ``rows``."""
    if rows == x.shape[0]:
        return x
    return torch.cat([x, x.new_zeros((rows - x.shape[0], *x.shape[1:]))])


@functools.cache  # a property of the CPU: asked once, not on every forecast
def native_bf16() -> bool:
    """True where this CPU has oneDNN's bf16 matrix kernels (AVX-512 with bf16 or AMX; oneDNN's own test).

    Elsewhere (AVX2-only CPUs, e.g. many AMD EPYC and older Xeons) torch multiplies bf16 matrices on a
    reference path, far slower than fp32.
    """
    return torch.backends.mkldnn.is_available() and bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())


def runnable_precision(precision: str, native: bool | None = None) -> str:
    """The precision a bundle's ``precision`` runs at on this CPU: ``fp32`` for ``bf16`` without native bf16
    kernels (``native``: None asks ``native_bf16``), else itself. ValueError for an unknown precision.

    Why fp32 and not bf16 anyway: without the kernels bf16 is several times slower than fp32, and fp32 is
    the network bf16 was checked against.
    """
    precision_dtype(precision)
    if precision == "bf16" and not (native_bf16() if native is None else native):
        return "fp32"
    return precision


def precision_dtype(precision: str) -> torch.dtype:
    """The matmul dtype of a precision setting; ValueError for an unknown one."""
    if precision not in PRECISIONS or precision not in DTYPES:
        raise ValueError(f"precision must be one of {list(PRECISIONS)}, got {precision!r}")
    return DTYPES[precision]


class InferencePolicy:
    """``encode_history`` and ``denoise`` of a policy at ``precision``; fp32 in, fp32 out.

    The sampler reads ``schedule``, ``output_kind`` and ``denoise`` from it as from the policy itself.
    The source policy is not changed (training and the fp32 path keep using it). ``pack``: bf16 weights
    packed once for oneDNN (``_pack_linears``; the same bits); False only to time the unpacked products.
    """

    def __init__(self, policy: ActionPolicy, precision: str = "fp32", compile: bool = False, pack: bool = True):
        self.dtype = precision_dtype(precision)
        self.precision, self.compiled = precision, compile
        self.cfg = policy.cfg
        self.schedule = policy.schedule
        self.output_kind, self.clip_sample = policy.output_kind, policy.clip_sample
        self.history = policy.history  # its masked_input stays fp32; only the MLP runs at self.dtype
        self.code_bits = policy.code_bits
        self.history_encoder = _cast(policy.history.mlp, self.dtype)  # the HistoryEncoder's MLP at this dtype
        self.denoiser = _cast(policy.denoiser, self.dtype)
        if pack and not compile:  # inductor packs the weights of its own graphs (freezing)
            for module in (self.history_encoder, self.denoiser):
                _pack_linears(module)
        self._transformer = isinstance(self.denoiser, TransformerDenoiser)
        if not self._transformer and not isinstance(self.denoiser, MLPDenoiser):
            raise ValueError(f"no inference path for {type(self.denoiser).__name__}")
        self._network = self._denoiser_output
        if compile:
            # One graph for every batch size and every tau >= 2 (dynamic shapes); sizes 1 get their own,
            # so warm_up compiles both before the first request. Freezing lets inductor pre-pack the weights.
            self._network = torch.compile(self._denoiser_output, dynamic=True, options={"freezing": True})

    def encode_history(self, feats: torch.Tensor) -> torch.Tensor:
        """History encoding ``(B, d_model)`` fp32 of features ``(B, obs_steps, F)`` fp32."""
        x = self.history.masked_input(feats).to(self.dtype)
        if self.dtype == torch.float32:
            return self.history_encoder(x).float()
        b = x.shape[0]
        x = _pad_rows(x, bucket_rows(b))
        for layer in self.history_encoder:  # the module's own layers, the products through _linear (packed)
            x = _linear(layer, x) if isinstance(layer, nn.Linear) else layer(x)
        return x[:b].float()

    def denoise(self, cond: torch.Tensor, a_k: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
        """As ``ActionPolicy.denoise`` without a padding mask: cond (B, d), a_k (B, tau, n_bits), k (B,)."""
        if self.compiled and a_k.shape[0] == 1:  # batch 1 would need a graph of its own: pad to 2
            return self._network(cond.expand(2, -1), a_k.expand(2, -1, -1), k.expand(2))[:1]
        return self._bucketed(self._network, cond, a_k, k)

    def code_logits(self, cond: torch.Tensor, a_k: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
        """As ``ActionPolicy.code_logits``: (B, tau, n_codes) fp32. Runs eager even when compiled (it is the one
        last-step call of a forecast that samples its codes)."""
        require_code_logits(self.cfg)
        return self._bucketed(self._raw_output, cond, a_k, k)

    def _bucketed(self, forward, cond: torch.Tensor, a_k: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
        """``forward(cond, a_k, k)`` with the rows padded to their bucket on the reduced-precision path."""
        b = a_k.shape[0]
        rows = b if self.dtype == torch.float32 else bucket_rows(b)  # rows are independent: padding is inert
        if rows == b:
            return forward(cond, a_k, k)
        return forward(_pad_rows(cond, rows), _pad_rows(a_k, rows), _pad_rows(k, rows))[:b]

    def warm_up(self, max_tokens: int) -> None:
        """Compile (when compiled) every graph a request can need: tau = 1 and tau >= 2, any batch."""
        if not self.compiled:
            return
        with torch.inference_mode():
            for tau in sorted({1, min(2, max_tokens)}):
                self.denoise(torch.zeros(2, self.cfg.d_model), torch.zeros(2, tau, self.cfg.n_bits),
                             torch.zeros(2, dtype=torch.long))

    def _raw_output(self, cond: torch.Tensor, a_k: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
        # Eager fp32 keeps the module's own forward: its fused fp32 attention kernel measured faster than the
        # broadcast one (speed.md), and it is the exact fp32 network. Compiled or bf16: the hand-written one.
        if self._transformer and (self.compiled or self.dtype != torch.float32):
            return transformer_forward(self.denoiser, cond, a_k, k)
        return self.denoiser(cond.to(self.dtype), a_k.to(self.dtype), k).float()

    def _denoiser_output(self, cond: torch.Tensor, a_k: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
        out = self._raw_output(cond, a_k, k)
        if self.cfg.prediction != "codes":
            return out
        return torch.softmax(out, -1) @ self.code_bits


def _cast(module: nn.Module, dtype: torch.dtype) -> nn.Module:
    """An eval-mode copy of ``module`` at ``dtype`` (the module itself where that is its dtype)."""
    if next(module.parameters()).dtype == dtype:
        return module
    return copy.deepcopy(module).to(dtype).eval()


def transformer_forward(den: TransformerDenoiser, cond: torch.Tensor, a_k: torch.Tensor,
                        k: torch.Tensor) -> torch.Tensor:
    """``den(cond, a_k, k)`` (no padding) -> (B, tau, out) fp32; each product at its weights' dtype.

    cond (B, d) fp32, a_k (B, tau, n_bits) fp32, k (B,) long. Same function as the module's forward
    (nn.TransformerEncoderLayer, norm_first, GELU, no dropout), computed in another order. The weights
    carry the precision: a layer kept in fp32 stays fp32.
    """
    tau = a_k.shape[1]
    s = den.step(k).float()
    tokens = _linear(den.inp, a_k).float() + den.pos[:tau].float() + s[:, None]
    x = torch.cat([(cond + s)[:, None], tokens], 1)  # (B, 1 + tau, d) fp32
    for layer in den.blocks.layers:
        x = x + _attention(layer, _norm(layer.norm1, x))
        h = _linear(layer.linear1, _norm(layer.norm2, x))
        x = x + _linear(layer.linear2, F.gelu(h)).float()
    head_norm, head = den.out
    return _linear(head, _norm(head_norm, x[:, 1:])).float()


def _norm(ln: nn.LayerNorm, x: torch.Tensor) -> torch.Tensor:
    return F.layer_norm(x, ln.normalized_shape, ln.weight.float(), ln.bias.float(), ln.eps)


def _pack_linears(module: nn.Module) -> None:
    """Give each bf16 ``nn.Linear`` of ``module`` (and each attention's input projection) its weight packed
    once into oneDNN's blocked layout, for ``_linear``.

    Unpacked, oneDNN reorders the weight on every product: at sampling sizes (80 to 5,000 rows) a quarter
    to a third of the product's time. The packed product gives the same bits (tests/model/
    test_inference_precision.py). Nothing is packed without oneDNN's bf16 kernels.
    """
    if not (torch.backends.mkldnn.is_available() and torch.ops.mkldnn._is_mkldnn_bf16_supported()):
        return
    for m in module.modules():
        if isinstance(m, nn.Linear) and m.weight.dtype == torch.bfloat16:
            m.packed_weight = _packed(m.weight)
        elif isinstance(m, nn.MultiheadAttention) and m.in_proj_weight.dtype == torch.bfloat16:
            m.packed_in_proj_weight = _packed(m.in_proj_weight)


def _packed(weight: torch.Tensor) -> torch.Tensor:
    with torch.no_grad():
        return torch.ops.mkldnn._reorder_linear_weight(weight.detach(), 64)  # 64: a row-count hint only


def _product(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None, packed: torch.Tensor | None):
    """x @ weight.T + bias, at the weight's dtype, through the packed weight where there is one."""
    x = x.to(weight.dtype)
    if packed is None:
        return F.linear(x, weight, bias)
    return torch.ops.mkldnn._linear_pointwise(x, packed, bias, "none", [], "")


def _linear(lin: nn.Linear, x: torch.Tensor) -> torch.Tensor:
    return _product(x, lin.weight, lin.bias, getattr(lin, "packed_weight", None))


def _attention(layer: nn.TransformerEncoderLayer, h: torch.Tensor) -> torch.Tensor:
    """Self-attention of ``layer`` over (B, L, d) at its weights' dtype -> (B, L, d) fp32.

    L is 1 + tau <= 7: scores and the weighted sum are broadcast products over the L keys (B*heads
    tiny matmuls would each cost more in dispatch than in arithmetic).
    """
    attn = layer.self_attn
    b, n, d = h.shape
    heads = attn.num_heads
    qkv = _product(h, attn.in_proj_weight, attn.in_proj_bias, getattr(attn, "packed_in_proj_weight", None))
    qkv = qkv.float().view(b, n, 3, heads, d // heads)
    q, key, v = qkv.unbind(2)  # (B, L, H, hd)
    scores = (q.unsqueeze(2) * key.unsqueeze(1)).sum(-1) * (1.0 / math.sqrt(d // heads))  # (B, Lq, Lk, H)
    weights = torch.softmax(scores, dim=2)
    mixed = (weights.unsqueeze(-1) * v.unsqueeze(1)).sum(2).reshape(b, n, d)  # (B, Lq, d)
    return _linear(attn.out_proj, mixed).float()
