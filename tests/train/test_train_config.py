"""Config files, presets and ``--config.KEY=VALUE`` overrides (no jax needed)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from nerfrpn_jax.cli import build_parser, main
from nerfrpn_jax.train.config_utils import (
    ConfigError,
    apply_overrides,
    config_differences,
    load_config,
    parse_override_value,
    split_overrides,
    write_config,
)

REPO = Path(__file__).resolve().parents[2]
PAPER_CONFIGS = [f"{h}_{b}" for h in ("anchor", "fcos") for b in ("vgg19", "resnet50", "swin_s")]


@pytest.mark.parametrize("name", PAPER_CONFIGS)
def test_paper_configs_hold_the_paper_hyperparameters(name):
    c = load_config(str(REPO / "configs" / f"{name}.py"))
    head, backbone = name.split("_", 1)
    assert (c.model.head, c.model.backbone) == (head, backbone)
    o = c.optim
    assert (o.lr, o.weight_decay, o.grad_clip_norm) == (3e-4, 1e-3, 0.1)
    assert (o.schedule, o.warmup_fraction, o.div_factor, o.final_div_factor) == ("one_cycle", 0.3, 25.0, 1e4)
    assert (o.b1, o.b2, o.eps) == (0.9, 0.999, 1e-8)
    assert (c.train.num_epochs, c.train.num_steps, c.train.batch_size) == (200, 0, 8)
    a = c.augment
    assert a.enabled and (a.p_flip, a.p_rot90, a.p_rotate) == (0.5, 0.5, 0.5)
    assert (a.max_angle_deg, a.scale_min, a.scale_max) == (10.0, 0.9, 1.1)
    p = c.postprocess
    assert (p.nms_iou, p.pre_nms_top_k, p.post_nms_top_k, p.min_size) == (0.1, 2500, 2500, 1e-3)
    assert tuple(c.eval.top_ks) == (300, 1000, 2500) and tuple(c.eval.iou_thresholds) == (0.25, 0.5)
    assert c.eval.best_metric == "recall_50"
    assert (c.model.fpn_channels, c.model.head_convs) == (256, 4)
    assert c.fcos.reg_loss == "iou" and c.fcos.reg_weight == 1.0 and c.fcos.center_radius == 1.5
    assert tuple(map(tuple, c.fcos.size_ranges)) == ((-1, 16), (16, 32), (32, 64), (64, math.inf))
    an = c.anchor
    assert (an.pos_iou, an.neg_iou, an.num_samples, an.positive_fraction) == (0.35, 0.2, 256, 0.5)
    assert (c.anchor.reg_loss, c.anchor.reg_weight) == ("smooth_l1", 5.0)
    assert tuple(c.anchor.sizes) == (8, 16, 32, 64)
    assert c.data.preset == "front3d" and (c.data.max_res, c.data.density) == (160, "ngp_exp")
    if backbone == "swin_s":
        assert c.model.backbone_kwargs.drop_path_rate == 0.1


@pytest.mark.parametrize("preset, max_res, density", [("hypersim", 200, "alpha"), ("scannet", 256, "relu"),
                                                      ("front3d", 160, "ngp_exp")])
def test_dataset_presets_via_config_argument(preset, max_res, density):
    c = load_config(f"{REPO / 'configs' / 'fcos_vgg19.py'}:{preset}")
    assert (c.data.preset, c.data.max_res, c.data.density) == (preset, max_res, density)


def test_unknown_preset_and_missing_file_fail_clearly(tmp_path):
    with pytest.raises(ValueError, match="unknown dataset preset 'nope'"):
        load_config(f"{REPO / 'configs' / 'fcos_vgg19.py'}:nope")
    with pytest.raises(ConfigError, match="not found"):
        load_config(str(tmp_path / "missing.py"))
    (tmp_path / "empty.py").write_text("x = 1\n")
    with pytest.raises(ConfigError, match="no get_config"):
        load_config(str(tmp_path / "empty.py"))


def test_cpu_config_is_small_and_keeps_the_schedule():
    c = load_config(str(REPO / "configs" / "synth_fcos_tiny.py"))
    assert c.data.preset == "synth" and c.data.density == ""
    assert c.train.batch_size == 2 and c.train.num_steps > 0
    assert c.model.fpn_channels < 256 and c.model.backbone_kwargs.width_mult < 1
    assert c.optim.lr == 3e-4 and c.optim.schedule == "one_cycle"


def test_split_overrides_both_forms_in_order():
    rest, ov = split_overrides(["--config", "a.py", "--config.optim.lr=1e-4", "--resume",
                                "--config.train.num_steps", "5", "--config.x.y=a=b"])
    assert rest == ["--config", "a.py", "--resume"]
    assert ov == [("optim.lr", "1e-4"), ("train.num_steps", "5"), ("x.y", "a=b")]
    with pytest.raises(ConfigError, match="missing value"):
        split_overrides(["--config.optim.lr"])


def test_override_values_follow_the_field_types():
    c = load_config(str(REPO / "configs" / "fcos_vgg19.py"))
    apply_overrides(c, [("optim.lr", "1e-4"), ("train.batch_size", "4"), ("augment.enabled", "False"),
                        ("eval.top_ks", "100,200"), ("eval.iou_thresholds", "(0.5,)"), ("data.root", "/d"),
                        ("optim.weight_decay", "0"), ("data.pad_shape", "(64,64,32)")])
    assert c.optim.lr == 1e-4 and c.train.batch_size == 4 and c.augment.enabled is False
    assert tuple(c.eval.top_ks) == (100, 200) and tuple(c.eval.iou_thresholds) == (0.5,)
    assert c.data.root == "/d" and c.optim.weight_decay == 0.0 and isinstance(c.optim.weight_decay, float)
    assert tuple(c.data.pad_shape) == (64, 64, 32)


@pytest.mark.parametrize("key, value, message", [
    ("optim.lrr", "1", "no such config key; did you mean optim.lr"),
    ("train.batch_size", "2.5", "expected int"),
    ("augment.enabled", "maybe", "expected a boolean"),
    ("optim", "1", "group of settings"),
])
def test_bad_overrides_raise(key, value, message):
    c = load_config(str(REPO / "configs" / "fcos_vgg19.py"))
    with pytest.raises(ConfigError, match=message):
        apply_overrides(c, [(key, value)])


def test_parse_override_value_bools_and_literals():
    assert parse_override_value("yes", bool) is True and parse_override_value("0", bool) is False
    assert parse_override_value("3", float) == 3.0 and parse_override_value("1e3", float) == 1000.0
    assert parse_override_value("[1, 2]", tuple) == (1, 2)
    assert parse_override_value("a,b", tuple) == ("a", "b")
    assert parse_override_value("abc", type(None)) == "abc" and parse_override_value("7", type(None)) == 7


def test_nerfrpn_train_cli_parses_overrides_anywhere(capsys):
    args = build_parser().parse_args(["train", "--config", "configs/fcos_vgg19.py", "--config.optim.lr=1e-4",
                                      "--workdir", "w", "--resume", "--config.train.num_steps", "5"])
    assert args.config == "configs/fcos_vgg19.py" and args.workdir == "w" and args.resume
    assert args.config_overrides == [("optim.lr", "1e-4"), ("train.num_steps", "5")]
    rc = main(["train", "--config", str(REPO / "configs" / "anchor_swin_s.py") + ":scannet", "--print-config",
               "--config.optim.lr=2e-4", "--config.postprocess.nms_iou=0.3"])
    assert rc == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed["optim"]["lr"] == 2e-4 and printed["postprocess"]["nms_iou"] == 0.3
    assert printed["data"]["density"] == "relu" and printed["model"]["backbone"] == "swin_s"
    rc = main(["train", "--config", str(REPO / "configs" / "fcos_vgg19.py"), "--print-config",
               "--config.optim.nope=1"])
    assert rc == 2 and "no such config key" in capsys.readouterr().err


def test_write_config_and_differences(tmp_path):
    c = load_config(str(REPO / "configs" / "fcos_vgg19.py"))
    path = write_config(c, tmp_path / "config.json")
    old = json.loads(path.read_text())
    apply_overrides(c, [("optim.lr", "1e-3")])
    new = json.loads(write_config(c, tmp_path / "config.json").read_text())
    assert config_differences(old, new) == ["optim.lr: 0.0003 -> 0.001"]
    assert not list(tmp_path.glob(".*.tmp"))


def _resolved_specs() -> dict:
    return json.loads((Path(__file__).with_name("resolved_configs.json")).read_text())


@pytest.mark.parametrize("spec", sorted(_resolved_specs()))
def test_config_files_resolve_to_the_recorded_values(spec):
    """Every config file (and dataset preset) resolves to the values recorded in
    resolved_configs.json (written from the configs before they stated their own values);
    a deliberate change to a config updates that file in the same commit."""
    from nerfrpn_jax.train.config_utils import config_to_json
    from nerfrpn_jax.train.presets import check_config

    config = load_config(str(REPO / "configs" / spec))
    check_config(config)
    got = json.loads(config_to_json(config))
    assert config_differences(_resolved_specs()[spec], got) == []


def test_check_config_names_what_is_missing_or_unknown():
    from nerfrpn_jax.train.presets import check_config

    c = load_config(str(REPO / "configs" / "fcos_vgg19.py"))
    del c.optim["lr"]
    del c.eval["top_ks"]
    with pytest.raises(ValueError, match=r"lacks optim\.lr, eval\.top_ks"):
        check_config(c)
    c = load_config(str(REPO / "configs" / "fcos_vgg19.py"))
    c.model.backbone = "vgg16"
    with pytest.raises(ValueError, match="unknown backbone 'vgg16'"):
        check_config(c)


def test_config_files_import_their_own_siblings(tmp_path):
    """Two config folders with a sibling module of the same name each get their own, and a
    missing sibling is a ConfigError naming it."""
    for value in (1, 2):
        folder = tmp_path / f"c{value}"
        folder.mkdir()
        (folder / "shared_base.py").write_text(f"VALUE = {value}\n")
        (folder / "cfg.py").write_text("import ml_collections\nimport shared_base\n\n\ndef get_config():\n"
                                       "    return ml_collections.ConfigDict(dict(value=shared_base.VALUE))\n")
    assert [load_config(str(tmp_path / f"c{v}" / "cfg.py")).value for v in (1, 2, 1)] == [1, 2, 1]
    (tmp_path / "c1" / "shared_base.py").unlink()
    with pytest.raises(ConfigError, match="No module named 'shared_base'"):
        load_config(str(tmp_path / "c1" / "cfg.py"))
