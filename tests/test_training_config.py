"""The shared JSON round trip of training configs and the shared CLI options."""

import argparse
import json

import pytest

from mfjax.training.cli import add_run_args
from mfjax.training.contact import ContactTrainConfig
from mfjax.training.cvae import TrainConfig


@pytest.mark.parametrize("cls", [TrainConfig, ContactTrainConfig])
def test_json_round_trip_restores_tuples(cls):
    c = cls(height_scale=(0.8, 1.2), steps=7)
    d = json.loads(json.dumps(c.to_dict()))
    assert d["height_scale"] == [0.8, 1.2]
    back = cls.from_dict(d)
    assert back == c and isinstance(back.height_scale, tuple)


@pytest.mark.parametrize("cls", [TrainConfig, ContactTrainConfig])
def test_unknown_fields_are_named(cls):
    with pytest.raises(ValueError, match="bogus_field"):
        cls.from_dict({"steps": 3, "bogus_field": 1})


@pytest.mark.parametrize("cls", [TrainConfig, ContactTrainConfig])
def test_cli_defaults_are_the_config_defaults(cls):
    p = argparse.ArgumentParser()
    add_run_args(p, cls, ["base"], "")
    a = p.parse_args([])
    c = cls()
    for f in ("steps", "batch_size", "lr", "warmup_steps", "decay", "weight_decay",
              "clip_norm", "seed", "save_every", "log_every", "rotation_deg"):
        assert getattr(a, f) == getattr(c, f), f
    # both spellings of the time limit reach one option
    assert p.parse_args(["--time-limit-min", "2.5"]).max_minutes == 2.5
    assert p.parse_args(["--max-minutes", "1"]).max_minutes == 1.0


@pytest.mark.parametrize("cli", ["train_cvae", "train_contact"])
def test_eval_only_with_init_from_is_refused(cli, tmp_path, capsys):
    # --eval-only scores the model in --workdir; a start checkpoint there would be ignored.
    import importlib
    main = importlib.import_module(f"experiments.{cli}").main
    rc = main(["--data", str(tmp_path), "--workdir", str(tmp_path / "w"), "--eval-only",
               "--init-from", "data/checkpoints/" + cli.split("_")[1]])
    assert rc == 2
    assert "--eval-only evaluates the model in --workdir" in capsys.readouterr().err


def test_train_contact_init_from_takes_only_loss_overrides():
    # The saved parameters fix the architecture; the loss fields may be overridden.
    from experiments import train_contact
    from mfjax.models import contact_cvae as cc
    shipped = cc.contact_config("data/checkpoints/contact")
    args = train_contact.parse_args(["--init-from", "data/checkpoints/contact",
                                     "--model-override", '{"heat_sigma": 0.03}'])
    cfg = train_contact.model_config(args)
    assert shipped.heat_sigma != 0.03  # else the check below could not fail
    assert cfg.heat_sigma == 0.03 and cfg.architecture() == shipped.architecture()
    args = train_contact.parse_args(["--init-from", "data/checkpoints/contact",
                                     "--model-override", '{"latent_dim": 8}'])
    with pytest.raises(SystemExit, match="latent_dim"):
        train_contact.model_config(args)
