"""``irmap bench learners``: a tiny run prints a row for every shipped model (times are never asserted)."""

from __future__ import annotations

import json
import re

from irmap.framework.cli import main
from irmap.benchmarks.learners import MODELS_DIR, shipped_models
from irmap.benchmarks.learners import table as table_of
from irmap.framework.mapping.robot import STEP_S

ROW = re.compile(r"^(\S+)\s+(\S+ v\d+)\s+(\d+)\s+" + r"\s+".join([r"(\d+\.\d{3})"] * 6) + r"\s+(\d+\.\d\d)\s")


def rows(out: str) -> dict[str, tuple]:
    return {m.group(1): m.groups()[1:] for line in out.splitlines() if (m := ROW.match(line))}


def test_every_shipped_model_gets_a_row_with_its_features_inference_and_step(capsys):
    names = shipped_models()
    assert set(names) == {p.stem for p in MODELS_DIR.glob("*.onnx")} and names[0] == "nb"
    assert main(["bench", "learners", "--duration", "0.2", "--no-pin"]) == 0
    out = capsys.readouterr().out
    assert f"{round(0.2 / STEP_S)} scans of test_unstructured" in out
    got = rows(out)
    assert list(got) == names, out
    for name, (features, cells, *ms, ratio) in got.items():
        f_med, f_p99, i_med, i_p99, s_med, s_p99 = map(float, ms)
        assert int(cells) > 100 and 0 < f_med <= f_p99 and 0 < i_med <= i_p99 and 0 < s_med <= s_p99, name
        assert float(ratio) > 0
    assert got["nb"][-1] == "1.00" and got["nn_plus"][0] == "beams v1" and got["ada"][0] == "paper v1"
    assert re.search(r"^ada .* <5 +2\.59 +\d+x$", out, re.M)  # issue #4's aim and the paper's Table 2


def test_ratios_are_to_the_first_model_given_and_unknown_models_are_refused(capsys):
    assert main(["bench", "learners", "--models", "dt", str(MODELS_DIR / "nn.onnx"), "--duration", "0.1",
                 "--no-pin"]) == 0
    out = capsys.readouterr().out
    assert list(rows(out)) == ["dt", "nn"] and rows(out)["dt"][-1] == "1.00" and "step / dt" in out
    assert main(["bench", "learners", "--models", "nb", "no_such_model", "--no-pin"]) == 2
    got = capsys.readouterr()
    assert "no model 'no_such_model'" in got.err and got.out == ""


def test_json_holds_the_figures_of_the_table(capsys):
    assert main(["bench", "learners", "--models", "nn", "dt", "--duration", "0.1", "--no-pin", "--quiet"]) == 0
    table = rows(capsys.readouterr().out)
    assert main(["bench", "learners", "--models", "nn", "dt", "--duration", "0.1", "--no-pin", "--json"]) == 0
    f = json.loads(capsys.readouterr().out)
    assert (f["benchmark"], f["world"], f["scans"], f["reference"]) == ("learners", "test_unstructured",
                                                                       round(0.1 / STEP_S), "nn")
    assert f["onnxruntime"]["intra_op_threads"] == f["onnxruntime"]["inter_op_threads"] == 1
    assert [m["name"] for m in f["models"]] == list(table) == ["nn", "dt"]
    for m in f["models"]:
        # the table's columns, from the same kind of run (times differ between runs; their shape does not)
        assert f"{m['feature_set']} v{m['feature_version']}" == table[m["name"]][0]
        assert m["cells_per_scan"] == float(table[m["name"]][1])  # the same scans: the same cells
        for key in ("features_ms", "inference_ms", "step_ms"):
            assert 0 < m[key]["median"] <= m[key]["p99"], (m["name"], key)
    # the table is made from these figures: rendered from the JSON, each cell is a figure, rounded
    rendered = rows("\n".join(table_of(f["models"])))
    for m in f["models"]:
        want = [m[k][q] for k in ("features_ms", "inference_ms", "step_ms") for q in ("median", "p99")]
        assert rendered[m["name"]][2:] == (*(f"{v:.3f}" for v in want), f"{m['step_ratio']:.2f}")
    nn, dt = f["models"]
    assert nn["step_ratio"] == 1.0 and dt["step_ratio"] == dt["step_ms"]["median"] / nn["step_ms"]["median"]
    assert (nn["aim_ms"], nn["paper_step_s"]) == (1.0, 1.43)
    assert nn["paper_over_step"] == 1.43e3 / nn["step_ms"]["median"]
