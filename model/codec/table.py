"""``CodeTable``: a codec's decoded chunk table, with which tokens are decoded, futures encoded, and guidance
relaxes the decoding; one per loaded codec, shared by every engine that answers in its tokens."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from model.codec.chunking import ChunkGeometry, decode_from, encode_search, indices_by_length, start_frames
from model.codec.haq import HAQCodec


@dataclass(frozen=True)
class CodeTable:
    codec: HAQCodec
    geo: ChunkGeometry
    table: np.ndarray  # (codebook_size, chunk_steps, 2) float64: each code decoded in its chunk frame
    # The same table as float32 torch, made outside inference mode so that autograd may use it in guidance.
    table_tensor: torch.Tensor

    @classmethod
    def of(cls, codec: HAQCodec, min_step: float) -> CodeTable:
        """The table of ``codec``; ``min_step`` (m) is the step below which a walker keeps its heading."""
        geo = ChunkGeometry(codec.cfg.chunk_steps, codec.cfg.scale_floor, min_step)
        table = codec.code_table().double().numpy()
        return cls(codec, geo, table, torch.as_tensor(table, dtype=torch.float32))

    @property
    def codebook_size(self) -> int:
        return self.codec.cfg.codebook_size

    def decode_rows(self, histories: list[np.ndarray], tokens: np.ndarray,
                    frame: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None) -> np.ndarray:
        """World futures (R, tau * chunk_steps, 2) of tokens (R, tau), one row per history (R of (T_i, 2));
        ``frame``: their ``start_frames`` when the caller has them already."""
        return decode_from(start_frames(histories, self.geo) if frame is None else frame, tokens, self.table,
                           self.geo)

    def encode_rows(self, histories: np.ndarray, futures: np.ndarray, beam: int) -> np.ndarray:
        """Tokens (R, tau) of world futures (R, tau * chunk_steps, 2) after histories (R, T, 2) of one length."""
        return encode_search(histories, futures, self.table, self.geo, beam=beam)

    def encode_draws(self, world: np.ndarray, histories: list[np.ndarray], beam: int) -> np.ndarray:
        """Tokens ``(A * K, tau)``, agent-major, of world draws ``(A, K, tau * chunk_steps, 2)``, each encoded after
        its agent's history (A of (T_i, 2)); histories of one length are searched together."""
        a, k, steps = world.shape[:3]
        tau = steps // self.geo.chunk_steps
        tokens = np.zeros((a, k, tau), np.int64)
        for idx in indices_by_length(histories):
            rows = np.repeat(np.stack([histories[i] for i in idx]), k, 0)
            tokens[idx] = self.encode_rows(rows, world[idx].reshape(len(idx) * k, steps, 2), beam).reshape(
                len(idx), k, tau)
        return tokens.reshape(a * k, tau)
