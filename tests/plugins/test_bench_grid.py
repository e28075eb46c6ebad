"""``irmap bench grid``: a tiny run in process and through a real grid node (rates are never asserted, counts are)."""

from __future__ import annotations

import re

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


def test_in_process_only_starts_no_node(capsys):
    assert main(["bench", "grid", "--duration", "0.1", "--patches", "5", "--turn", "5", "--no-bus",
                 "--no-pin"]) == 0
    out = capsys.readouterr().out
    assert list(rows(out, 2)) == ["classic", "nn"] and "grid node" not in out and "bus /" not in out
    assert main(["bench", "grid", "--patches", "0", "--no-pin"]) == 2
