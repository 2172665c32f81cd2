"""Config dataclasses: strict round trips, InferenceConfig's checks, and the CLI defaults that come from them."""

import pytest

from model.cli.main import build_parser, main, train_job
from model.config import DataConfig, InferenceConfig, PolicyConfig, TrainConfig, from_dict, to_dict


def test_from_dict_round_trips_and_refuses_missing_and_unknown_keys():
    data = to_dict(DataConfig(obs_steps=6))
    assert from_dict(DataConfig, data) == DataConfig(obs_steps=6)
    with pytest.raises(ValueError, match=r"missing config keys \['history_keep'\]"):
        from_dict(DataConfig, {k: v for k, v in data.items() if k != "history_keep"})
    with pytest.raises(ValueError, match=r"unknown config keys \['speed'\]"):
        from_dict(DataConfig, dict(data, speed=1.0))
    with pytest.raises(ValueError, match="expected a JSON object"):
        from_dict(DataConfig, [1, 2])


@pytest.mark.parametrize("changes, message", [
    ({"sampler": "euler"}, "sampler must be one of"),
    ({"sampler": "ddim", "steps": 0}, "steps must be >= 1 with sampler 'ddim'"),
    ({"steps": 3}, "steps must be 0 with sampler 'ddpm'"),
    ({"steps": 2.5}, "steps must be an integer"),
    ({"default_guidance_scale": -1.0}, "default_guidance_scale must be a finite number >= 0"),
    ({"default_guidance_scale": float("inf")}, "default_guidance_scale must be a finite number"),
    ({"guide_point": "x0"}, "guide_point must be one of"),
    ({"guide_last_steps": -1}, "guide_last_steps must be an integer >= 0"),
    ({"guide_gain": 0.0}, "guide_gain must be a finite number > 0"),
    ({"bit_temperature": "hot"}, "bit_temperature must be a finite number > 0"),
    ({"soft_decode": "mean"}, "soft_decode must be one of"),
    ({"encode_beam": 0}, "encode_beam must be an integer >= 1"),
    ({"context_source": "map"}, "context_source must be one of"),
    ({"default_tokens": True}, "default_tokens must be an integer >= 1"),
    ({"precision": "fp8"}, "precision must be one of"),
    ({"compile": "yes"}, "compile must be true or false"),
    ({"default_draw": -2}, "default_draw must be an integer >= 0"),
    ({"selection": "best"}, "selection must be one of"),
    ({"final_tokens": "argmax"}, "final_tokens must be one of"),
])
def test_inference_config_checks_every_field(changes, message):
    with pytest.raises(ValueError, match=message):
        InferenceConfig(**changes)


def test_inference_config_reports_every_problem_at_once():
    with pytest.raises(ValueError) as err:
        InferenceConfig(encode_beam=0, default_tokens=0)
    assert "encode_beam" in str(err.value) and "default_tokens" in str(err.value)


def test_inference_config_names_the_sampler_as_the_sampler_takes_it():
    assert InferenceConfig().ddim_steps is None
    assert InferenceConfig(sampler="ddim", steps=5).ddim_steps == 5


def _train_job(*extra):
    """The TrainJob of ``reachcast train --out x *extra``."""
    argv = ["train", "--out", "x", *extra]
    args = build_parser().parse_args(argv)
    args.argv = argv  # what the CLI's main records for the build list
    return train_job(args)


def test_train_sets_the_denoiser_depth():
    assert _train_job().policy.n_layers == PolicyConfig().n_layers
    assert (_train_job("--n-layers", "3", "--d-model", "96").policy.n_layers,
            _train_job("--d-model", "96").policy.d_model) == (3, 96)


def test_train_sets_the_weight_decay_and_refuses_a_negative_one(capsys):
    assert _train_job().train.weight_decay == TrainConfig().weight_decay
    assert _train_job("--weight-decay", "0.05").train.weight_decay == 0.05
    for bad in ("-0.1", "nan", "lots"):
        with pytest.raises(SystemExit):
            _train_job("--weight-decay", bad)
        assert "--weight-decay" in capsys.readouterr().err


@pytest.mark.parametrize("changes, message", [
    ({"seed": -1}, "seed must be an integer >= 0"),
    ({"batch_size": 0}, "batch_size must be an integer >= 1"),
    ({"policy_epochs": 0}, "policy_epochs must be an integer >= 1"),
    ({"codec_epochs": 1.5}, "codec_epochs must be an integer >= 0"),
    ({"codec_lr": 0.0}, "codec_lr must be a finite number > 0"),
    ({"policy_lr": float("nan")}, "policy_lr must be a finite number > 0"),
    ({"weight_decay": -1e-4}, "weight_decay must be a finite number >= 0"),
    ({"max_batches_per_epoch": -1}, "max_batches_per_epoch must be an integer >= 0"),
    ({"encode_beam": 0}, "encode_beam must be an integer >= 1"),
    ({"val_stride": 0}, "val_stride must be an integer >= 1"),
    ({"augment_copies": -2}, "augment_copies must be an integer >= 0"),
    ({"augment_reflect": 1.5}, r"augment_reflect must be a finite number in \[0, 1\]"),
    ({"augment_scale": 0.5}, "augment_scale must be a finite number >= 1"),
    ({"history_noise_m": -0.1}, "history_noise_m must be a finite number >= 0"),
    ({"train_context": "oracle"}, "train_context must be one of"),
    ({"epoch_metric": "val_fde"}, "epoch_metric must be one of"),
    ({"epoch_metric_samples": 0}, "epoch_metric_samples must be an integer >= 1"),
    ({"epoch_metric_windows": -5}, "epoch_metric_windows must be an integer >= 0"),
    ({"patience": True}, "patience must be an integer >= 0"),
    ({"ema_decay": 1.0}, r"ema_decay must be a finite number in \[0, 1\)"),
    ({"lr_schedule": "step"}, "lr_schedule must be one of"),
    ({"lr_warmup_epochs": -1}, "lr_warmup_epochs must be an integer >= 0"),
    ({"extra": ["note"]}, "extra must be a dict"),
])
def test_train_config_checks_every_field(changes, message):
    with pytest.raises(ValueError, match=message):
        TrainConfig(**changes)


def test_train_config_reports_every_problem_at_once_and_the_cli_before_any_work(tmp_path, capsys):
    with pytest.raises(ValueError) as err:
        TrainConfig(batch_size=0, ema_decay=2.0)
    assert "batch_size" in str(err.value) and "ema_decay" in str(err.value)
    # Before this check, an EMA decay of 1.5 failed only when the policy stage began, after the codec's training.
    out = tmp_path / "bundle"
    assert main(["train", "--out", str(out), "--ema-decay", "1.5", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "reachcast train: error: train config: ema_decay must be a finite number in [0, 1)" in err
    assert not out.exists()


def test_train_and_brs_help_show_the_defaults_of_the_configs(capsys):
    parser = build_parser()
    args = parser.parse_args(["train", "--out", "x"])
    tc = TrainConfig()
    assert (args.codec_epochs, args.policy_epochs, args.max_batches, args.beam, args.val_stride) == \
        (tc.codec_epochs, tc.policy_epochs, tc.max_batches_per_epoch, tc.encode_beam, tc.val_stride)
    for command in ("train", "brs"):
        with pytest.raises(SystemExit):
            parser.parse_args([command, "--help"])
        text = " ".join(capsys.readouterr().out.split())
        assert "(new bundle: 16)" in text  # --encode-beam, from InferenceConfig
        if command == "train":
            assert f"codec training epochs (default: {tc.codec_epochs})" in text
            assert f"policy training epochs (default: {tc.policy_epochs})" in text
        else:
            assert "(default: [1.0, 2.0, 3.0])" in text
