"""``irmap bench learners``: a tiny run prints a row for every shipped model (times are never asserted)."""

from __future__ import annotations

import re

from irmap.framework.cli import main
from irmap.learners_onnx.bench import MODELS_DIR, shipped_models
from irmap.framework.mapping.khepera3 import STEP_S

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
    assert "no model 'no_such_model'" in capsys.readouterr().err
