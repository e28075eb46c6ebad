"""``irmap bench grid``: a tiny run in process and through a real grid node (rates are never asserted, counts are)."""

from __future__ import annotations

import json
import re

from irmap.benchmarks import grid
from irmap.framework.cli import main

NUM = r"(\d+)\s+(\d+\.\d{3})"


def rows(out: str, modes: int) -> dict[str, list[float]]:
    pattern = re.compile(r"^(classic|nn)\s+(\d+)\s+" + r"\s+".join([NUM] * modes))
    return {m.group(1): [float(v) for v in m.groups()[1:]] for line in out.splitlines() if (m := pattern.match(line))}


def test_the_grid_node_integrates_every_patch_sent_and_each_mode_has_a_rate(capsys):
    assert main(["bench", "grid", "--duration", "0.2", "--patches", "30", "--turn", "10", "--window", "4",
                 "--no-pin"]) == 0
    out = capsys.readouterr().out
    assert re.search(r"^patches +/patch +(patches/s +Mcells/s +){3}integrate", out, re.M), out
    got = rows(out, 3)
    assert list(got) == ["classic", "nn"], out
    for kind, (cells, *rates) in got.items():
        assert cells > 0 and all(r > 0 for r in rates), (kind, out)
    assert got["nn"][0] > got["classic"][0]  # every cell in range vs the cells the beams cross
    # two kinds, each a warm-up turn of 10 and 30 measured patches: 80 sent, each integrated once
    assert "grid node: integrated 80 of the 80 patches sent (warm-up included), 0 duplicated, 0 rejected" in out
    assert "window 4, batches of 2" in out  # as the simulator batches with that window: half of it


def test_in_process_only_starts_no_node_and_its_json_holds_the_tables_figures(capsys):
    assert main(["bench", "grid", "--duration", "0.1", "--patches", "5", "--turn", "5", "--no-bus",
                 "--no-pin"]) == 0
    out = capsys.readouterr().out
    assert list(rows(out, 2)) == ["classic", "nn"] and "grid node" not in out and "bus /" not in out
    assert main(["bench", "grid", "--duration", "0.1", "--patches", "5", "--turn", "5", "--no-bus", "--no-pin",
                 "--json", "--quiet"]) == 0
    f = json.loads(capsys.readouterr().out)
    assert (f["benchmark"], f["learner"], f["patches"], f["turn"], f["window"], f["grid_node"]) == (
        "grid", "nn", 5, 5, None, None)
    assert [k["kind"] for k in f["kinds"]] == ["classic", "nn"]
    modes = ["integrate", "decode + integrate"]
    assert all(sorted(k["modes"]) == sorted(modes) and "cpu_busy" not in k for k in f["kinds"])
    # the table is made from these figures
    rendered = rows("\n".join(grid.table(f["kinds"])), 2)
    for k in f["kinds"]:
        want = [k["cells_per_patch"]] + [k["modes"][m][q] for m in modes for q in ("patches_per_s", "mcells_per_s")]
        assert rendered[k["kind"]] == [round(want[0]), *(round(v) if i % 2 == 0 else round(v, 3)
                                                          for i, v in enumerate(want[1:]))]


def test_bad_arguments_exit_2_with_the_reason_on_stderr(capsys):
    assert main(["bench", "grid", "--patches", "0", "--no-pin"]) == 2
    got = capsys.readouterr()
    assert got.out == "" and "bench grid: --patches, --turn, --window, --batch and --duration must be > 0" in got.err
    assert main(["bench", "grid", "--window", "4", "--batch", "8", "--no-pin"]) == 2
    assert "--batch 8 does not fit in --window 4" in capsys.readouterr().err
    assert main(["bench", "grid", "--world", "no_such_world", "--no-pin", "--json"]) == 2
    got = capsys.readouterr()
    assert got.out == "" and "no world 'no_such_world'" in got.err and "test_unstructured" in got.err


def test_the_grid_node_is_the_grid_kind_with_its_own_config_in_a_launch_manifest(tmp_path):
    """No second grid: the bus mode launches a manifest naming the `grid` kind, its config the kind's model."""
    import yaml

    from irmap.framework.manifest import load_manifest
    from irmap.plugins.grid import Config

    world = grid.shipped("worlds/demo.yaml")
    cfg = grid.grid_config(world, 0.025)
    assert isinstance(cfg, Config) and cfg.learners == [grid.STREAM] and cfg.world == world.resolve()
    (tmp_path / "m.yaml").write_text(yaml.safe_dump(grid.grid_manifest("s", "tcp/127.0.0.1:7447", cfg)))
    m = load_manifest(tmp_path / "m.yaml", [])
    assert list(m.nodes) == ["grid"] and m.nodes["grid"].kind == "grid" and m.configs["grid"] == cfg
