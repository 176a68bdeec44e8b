"""``headrecon combine --bespoke``: a bespoke model per scan label (paper Fig. 5b) beside
the combined model, from face scans in a directory and a labels file."""

from __future__ import annotations

import json

import numpy as np
import pytest

from headrecon.cli.main import main
from headrecon.io import load_model, save_model, write_mesh
from headrecon.synthetic import DefaultConfig, default_models

SMALL = DefaultConfig(n_head=60, n_face=80, n_test=6, head_components=40, face_components=50,
                      seed=3)


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    """Head and face model files and six held-out faces as OBJ scans."""
    d = tmp_path_factory.mktemp("combine-cli")
    synth = default_models(d / "cache", config=SMALL)
    save_model(synth.head_model, d / "head.npz")
    save_model(synth.face_model, d / "face.npz")
    scans = d / "scans"
    scans.mkdir()
    for i in range(6):
        write_mesh(synth.test_head_mesh(i, "face"), scans / f"s{i}.obj")
    return d


def _args(d, out, *extra):
    return ["combine", "--method", "reg", "--head", str(d / "head.npz"), "--face",
            str(d / "face.npz"), "--scans", str(d / "scans"), "-o", str(out),
            "--n-random-heads", "120", "--json", *extra]


def test_bespoke_models_per_label(inputs, tmp_path, capsys):
    labels = tmp_path / "labels.csv"
    labels.write_text("scan,label\n# two groups of three\n"
                      "s0,groupA\ns1,groupB\ns2,groupA\ns3,groupB\ns4,groupA\ns5,groupB\n")
    out = tmp_path / "out"
    rc = main(_args(inputs, out, "--bespoke", str(labels)))
    assert rc == 0
    summary = json.loads(capsys.readouterr().out)
    assert sorted(summary["bespoke"]) == ["groupA", "groupB"]
    parent = load_model(out / "cfhm-reg.npz")
    means = {}
    for label in ("groupA", "groupB"):
        info = summary["bespoke"][label]
        assert info["n_scans"] == 3 and info["components"] == 2
        assert info["output"] == str(out / f"cfhm-reg-{label}.npz")
        m = load_model(info["output"])
        assert m.info.name == f"cfhm-reg-{label}"
        assert m.info.extra["bespoke"] == {"label": label, "n_scans": 3, "of_scans": 6,
                                           "parent": "cfhm-reg"}
        assert m.n_vertices == parent.n_vertices
        assert m.expression_names == parent.expression_names
        means[label] = m.shape.mean
    # Each bespoke mean is the mean of its group's three reconstructions and the parent's
    # the mean of all six, so with two equal groups the parent mean is their average; the
    # groups are different people, so their means differ.
    np.testing.assert_allclose(parent.shape.mean, (means["groupA"] + means["groupB"]) / 2,
                               atol=1e-6)
    assert np.linalg.norm(means["groupA"] - means["groupB"], axis=1).mean() > 0.1
    cfg = json.loads((out / "combine-reg.config.json").read_text())
    assert cfg["config"]["bespoke"] == str(labels)


@pytest.mark.parametrize("text, extra, message", [
    ("s0,a\ns9,b\n", [], "unknown scans \\['s9'\\]"),
    ("s0,a/b\n", [], "it names a file"),
    ("s0,a,b\n", [], "expected 'scan,label'"),
    ("s0,a\ns0,b\n", [], "'s0' twice"),
    ("s0,a\n", ["--method", "gp"], "expected --method reg or ref"),
    ("s0,a\n", ["--bespoke-min-scans", "1"], "expected >= 2"),
])
def test_bespoke_bad_labels_fail_before_the_setup(inputs, tmp_path, capsys, text, extra,
                                                   message):
    labels = tmp_path / "labels.csv"
    labels.write_text(text)
    args = _args(inputs, tmp_path / "out", "--bespoke", str(labels), *extra)
    if "--method" in extra:
        i = args.index("--method")
        del args[i:i + 2]
    rc = main(args)
    assert rc == 2
    import re

    assert re.search(message, capsys.readouterr().err)
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize(
    ("extra", "stage1", "stage3"),
    [((), "transfer", "transfer"),
     (("--stage1", "nicp"), "nicp", "transfer"),
     (("--stage3", "nicp"), "transfer", "nicp"),
     (("--stage1", "nicp", "--stage3", "nicp"), "nicp", "nicp")],
)
def test_stage_options_reach_the_reg_config(extra, stage1, stage3):
    from headrecon.cli.combine import reg_config
    from headrecon.cli.main import build_parser

    args = build_parser().parse_args(
        ["combine", "--method", "reg", "--head", "h", "--face", "f", "-o", "o", *extra])
    cfg = reg_config(args)
    assert (cfg.stage1, cfg.stage3) == (stage1, stage3)


def test_the_removed_registration_flag_is_refused(capsys):
    from headrecon.cli.main import build_parser

    with pytest.raises(SystemExit):
        build_parser().parse_args(["combine", "--method", "reg", "--head", "h", "--face", "f",
                                   "-o", "o", "--registration", "nicp"])
    assert "--registration" in capsys.readouterr().err


def test_stage3_nicp_runs_from_the_command_line(inputs, tmp_path, capsys):
    out = tmp_path / "out3"
    rc = main(_args(inputs, out, "--stage3", "nicp"))
    assert rc == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["stage3"] == "nicp" and summary["stage1"] == "transfer"
    cfg = json.loads((out / "combine-reg.config.json").read_text())["config"]
    assert cfg["stage3"] == "nicp" and cfg["stage1"] == "transfer"
    assert load_model(out / "cfhm-reg.npz").shape.n_components >= 1
