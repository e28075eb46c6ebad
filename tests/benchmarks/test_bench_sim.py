"""``irmap bench sim``: a tiny run gives each world a row of real-time factors, as text and as JSON (times are
never asserted)."""

from __future__ import annotations

import json
import re

from irmap.benchmarks import sim
from irmap.framework.cli import main

ARGS = ["bench", "sim", "--duration", "0.2", "--worlds", "demo", "--variants", "cone", "--no-pin"]
#: a ratio may have two digits before its point: a run of 0.2 simulated s lasts about 2 ms, and on a loaded machine
#: one stall in the default's makes the cone ten times "faster" (it failed a clean-clone run once)
ROW = re.compile(r"^demo\s+(\d+\.\d) \((\d+\.\d\d)\)\s+(\d+\.\d) \((\d+\.\d\d)\)$", re.M)


def test_a_world_gets_the_default_and_each_variant_and_the_json_holds_the_same_figures(capsys):
    assert main([*ARGS, "--breakdown"]) == 0
    out = capsys.readouterr().out
    (default, one, cone, ratio), = ROW.findall(out)
    assert float(default) > 0 and one == "1.00" and float(cone) > 0 and float(ratio) > 0
    assert "where a default step's time goes (demo" in out and "physics (Bullet step)" in out

    assert main([*ARGS, "--breakdown", "--json", "--quiet"]) == 0
    f = json.loads(capsys.readouterr().out)
    assert (f["benchmark"], f["duration_s"], f["seed"], f["pinned_cpu"]) == ("sim", 0.2, 0, None)
    assert [v["name"] for v in f["variants"]] == ["default", "cone"]
    [w] = f["worlds"]
    assert w["world"] == "demo" and w["ratio"]["default"] == 1.0
    assert w["ratio"]["cone"] == w["rtf"]["cone"] / w["rtf"]["default"]
    b = f["breakdown"]
    assert b["world"] == "demo" and len(b["parts"]) == 10
    assert abs(sum(p["share"] for p in b["parts"]) - 1.0) < 1e-9  # the parts are the whole step
    # the text is made from these figures
    text = "\n".join(sim.table(f))
    (d, one, c, r), = ROW.findall(text)
    assert (d, c, r) == (f"{w['rtf']['default']:.1f}", f"{w['rtf']['cone']:.1f}", f"{w['ratio']['cone']:.2f}")


def test_unknown_variants_and_worlds_exit_2_naming_them(capsys):
    assert main(["bench", "sim", "--variants", "warp", "--no-pin"]) == 2
    got = capsys.readouterr()
    assert got.out == "" and "unknown variant(s) warp" in got.err and "cone" in got.err
    assert main(["bench", "sim", "--worlds", "atlantis", "--duration", "0.1", "--no-pin"]) == 2
    assert "no world 'atlantis'" in capsys.readouterr().err
    assert main(["bench", "sim", "--duration", "0", "--no-pin"]) == 2
    assert "--duration must be > 0" in capsys.readouterr().err
