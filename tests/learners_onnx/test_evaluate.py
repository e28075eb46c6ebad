"""irmap evaluate, in process: a short session of classic + two learners."""

import json
import math
import re

from irmap.framework.cli import main


def test_evaluate_writes_table_and_figure(tmp_path):
    rc = main(["evaluate", "--duration", "4", "--models", "nn", "dt", "--out", str(tmp_path)])
    assert rc == 0
    text = (tmp_path / "table2.md").read_text()
    assert "paper MSE" in text and "paper occupied" in text
    assert "irmap evaluate" in text and "seed 1" in text
    rows = {}
    for line in text.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) == 16 and cells[0] in ("classic", "nn", "dt"):
            rows[cells[0]] = cells
    assert set(rows) == {"classic", "nn", "dt"}
    for name, cells in rows.items():
        for v in cells[2:6]:  # fitness all / occupied, soft and thresholded
            assert math.isfinite(float(v)), (name, cells)
        assert re.fullmatch(r"0\.\d{4}|1\.0000", cells[2])
    assert rows["classic"][1] == "n/a"
    assert float(rows["nn"][1]) > 0
    assert rows["nn"][10] == "Neural Network" and rows["nn"][12] == "0.8641"
    assert rows["dt"][10] == "Decision Tree" and rows["dt"][11] == "0.1227"
    assert rows["nn"][9].startswith("gain ") and rows["classic"][9] == "-"
    assert rows["nn"][15] in ("both", "all only", "occupied only", "neither") and rows["classic"][15] == "-"
    assert (tmp_path / "figure9.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_evaluate_drives_with_the_controller_it_is_given_and_says_so(tmp_path):
    import yaml

    from irmap.learners_onnx.evaluate import build_manifest

    rc = main(["evaluate", "--duration", "4", "--models", "nn", "--stages", "--controller", "explore",
               "--out", str(tmp_path)])
    assert rc == 0
    manifest = yaml.safe_load((tmp_path / "manifest.yaml").read_text())
    assert manifest["nodes"]["sim"]["config"]["controller"] == "explore"
    text = (tmp_path / "table2.md").read_text()
    assert "driven by the explore controller" in text and "--controller explore" in text
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    assert metrics["sim"]["controller"] == "explore"
    # the default is left unsaid, so that an older run's manifest is the same one (and a protocol run is reused)
    default = build_manifest(str(tmp_path / "w.yaml"), 4.0, 1, ["nn"])
    assert "controller" not in default["nodes"]["sim"]["config"]
    assert build_manifest(str(tmp_path / "w.yaml"), 4.0, 1, ["nn"], controller="explore") == {
        **default, "nodes": {**default["nodes"], "sim": {**default["nodes"]["sim"], "config": {
            **default["nodes"]["sim"]["config"], "controller": "explore"}}}}


def test_evaluate_refuses_a_controller_it_does_not_know(capsys):
    import pytest

    with pytest.raises(SystemExit) as exit_:
        main(["evaluate", "--controller", "spiral"])
    assert exit_.value.code == 2
    assert "invalid choice: 'spiral'" in capsys.readouterr().err
