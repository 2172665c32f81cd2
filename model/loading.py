"""``load_forecaster``: any checkpoint directory, ours or a baseline's, in one call.

The manifest's ``"kind"`` picks the class: absent means our model (``Forecaster.load``);
"diffusion-bc" and "autoregressive" are the baselines of ``model.baselines``, "set-generator" its best-of-K
set generator.
"""

from __future__ import annotations

from pathlib import Path

from model.checkpoint import CheckpointError, read_manifest

KINDS = ("diffusion-bc", "autoregressive", "set-generator")


def load_forecaster(path: str | Path | None = None):
    """A forecaster with ``forecast``, ``feasibility``, ``data_cfg``, ``geo`` and ``info`` (default: shipped).

    Raises CheckpointError when the checkpoint is bad or of an unknown kind.
    """
    from model.forecaster import DEFAULT_CHECKPOINT, Forecaster

    path = DEFAULT_CHECKPOINT if path is None else Path(path)
    kind = read_manifest(path).get("kind")
    if kind is None:
        return Forecaster.load(path)
    if kind == "diffusion-bc":
        from model.baselines.forecasters import DiffusionBCForecaster

        return DiffusionBCForecaster.load(path)
    if kind == "autoregressive":
        from model.baselines.forecasters import AutoregressiveForecaster

        return AutoregressiveForecaster.load(path)
    if kind == "set-generator":
        from model.baselines.forecasters import SetGeneratorForecaster

        return SetGeneratorForecaster.load(path)
    raise CheckpointError(f"checkpoint {path}: unknown kind {kind!r}; expected none (reachcast) or one of {KINDS}")
