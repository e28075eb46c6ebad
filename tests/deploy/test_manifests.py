"""Every session manifest shipped in deploy/ passes `irmap check`: its kinds exist, its configs and files are valid."""

from __future__ import annotations

from pathlib import Path

import pytest

from irmap.framework.cli import main

REPO = Path(__file__).resolve().parents[2]
MANIFESTS = sorted(p for p in (REPO / "deploy").glob("*.yaml"))


def test_the_shipped_manifests_are_found():
    assert {p.name for p in MANIFESTS} >= {"demo.yaml", "compare.yaml", "swap.yaml"}


@pytest.mark.parametrize("manifest", MANIFESTS, ids=lambda p: p.name)
def test_each_manifest_checks(manifest, monkeypatch, capsys):
    monkeypatch.chdir(REPO)  # paths in the manifests are relative to the repository root
    assert main(["check", str(manifest)]) == 0, capsys.readouterr()


@pytest.mark.parametrize("manifest", MANIFESTS, ids=lambda p: p.name)
def test_every_shipped_node_is_restarted_on_failure(manifest, monkeypatch):
    from irmap.framework.manifest import load_manifest

    monkeypatch.chdir(REPO)
    m = load_manifest(manifest)
    assert {name: spec.restart.policy for name, spec in m.nodes.items()} == {name: "on-failure" for name in m.nodes}
