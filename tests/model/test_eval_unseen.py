"""``reachcast eval --unseen`` end to end with the shipped checkpoint, on tiny sets written here in the unseen sets'
formats (TrajNet chunks, CITR per-pedestrian CSVs at 29.97 fps, VRU timestamp CSVs at 50 Hz)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from model.cli.main import main
from model.data.unseen import find_set, load_set, speed_bin_names

AGENTS, DRAW, SEEDS = 24, 40, (3, 5)


def _line(rng, n, speed, dt):
    """(n, 2) a straight walk at ``speed`` m/s sampled every ``dt`` s, with a little tracker noise."""
    heading = rng.uniform(-np.pi, np.pi)
    steps = np.arange(n)[:, None] * dt * speed * np.array([np.cos(heading), np.sin(heading)])
    return steps + rng.uniform(-3, 3, 2) + rng.normal(0, 0.01, (n, 2))


def _write_sets(root, rng):
    arx = root / "arxiepiskopi1"
    arx.mkdir(parents=True)
    rows = [f"{(2 * i + k) * 10} {i + 1} {x:.3f} {y:.3f}" for i in range(30)
            for k, (x, y) in enumerate(_line(rng, 20, 0.2 + 0.05 * i, 0.4))]  # TrajNet chunks, ordered by id
    (arx / "arxiepiskopi1.txt").write_text("\n".join(rows) + "\n")
    for r in range(2):
        rec = root / "citr" / "p2p_bi" / f"recording_{r:02d}"
        rec.mkdir(parents=True)
        for p in (1, 2):
            walk = _line(rng, 420, 1.3, 1 / 29.97)  # 14 s: long enough for 8 -> 24
            rows = [f"{100 + f},{p},{x!r},{y!r},ped" for f, (x, y) in enumerate(walk.tolist())]
            (rec / f"p{p}.csv").write_text("frame,id,x,y,type\n" + "\n".join(rows) + "\n")
    for i in range(AGENTS + 1):
        kind, seconds = ("moving", 8.0) if i % 2 else ("waiting", 8.0)
        if i == AGENTS:
            kind, seconds = "starting", 3.0  # too short for a window: left out
        folder = root / "vru" / kind
        folder.mkdir(parents=True, exist_ok=True)
        walk = _line(rng, int(seconds * 50), 1.2 if kind == "moving" else 0.05, 0.02)
        rows = [f"{k},{k * 0.02:.2f},{x},{y}" for k, (x, y) in enumerate(walk)]
        (folder / f"{i}_1.csv").write_text(",timestamp,x,y\n" + "\n".join(rows) + "\n")


@pytest.fixture(scope="module")
def result(tmp_path_factory):
    root = tmp_path_factory.mktemp("unseen")
    _write_sets(root, np.random.default_rng(0))
    out = root / "out" / "unseen.json"
    assert main(["eval", "--unseen", "--unseen-dir", str(root), "--max-agents", str(AGENTS),
                 "--unseen-draw", str(DRAW), "--out", str(out), "--quiet", "--seeds", *map(str, SEEDS)]) == 0
    return json.loads(out.read_text()), out.with_suffix(".md").read_text(), root


def _cells(row):
    yield row["all"]
    yield from row["speed"].values()
    yield from row.get("behaviour", {}).values()


def test_every_set_engine_and_draw_is_scored_with_finite_positive_ratios(result):
    payload, _, _ = result
    engines = ("policy (guidance 1)", "set")
    assert payload["kinds"] == [k for e in engines for k in (e, f"{e}, draw {DRAW}")]
    sets = payload["sets"]
    assert {h: sets["citr"]["horizons"][h]["agents"] >= AGENTS for h in ("12", "24")} == {"12": True, "24": True}
    assert sets["arxiepiskopi1"]["horizons"]["12"]["agents"] == AGENTS  # taken until AGENTS agents
    assert sets["arxiepiskopi1"]["horizons"]["24"]["too_few"]  # 20-frame chunks: no 32-point window
    assert sets["vru"]["horizons"]["12"]["requests"] == sets["vru"]["horizons"]["12"]["agents"] == AGENTS
    assert sets["vru"]["horizons"]["24"]["too_few"]
    for name, horizon in (("arxiepiskopi1", "12"), ("citr", "12"), ("citr", "24"), ("vru", "12")):
        rows = sets[name]["horizons"][horizon]["rows"]
        assert list(rows) == payload["kinds"]
        for row in rows.values():
            assert list(row["speed"]) == speed_bin_names()
            assert sum(c["agents"] for c in row["speed"].values()) == row["all"]["agents"]
            for c in _cells(row):
                if c["agents"]:
                    assert all(math.isfinite(c[k]) and c[k] > 0 for k in ("ade_ratio", "fde_ratio")), c
    vru = sets["vru"]["horizons"]["12"]["rows"]["set"]["behaviour"]
    assert {k: v["agents"] for k, v in vru.items()} == {"moving": AGENTS // 2, "waiting": AGENTS // 2}
    assert payload["mean"]["12"]["set"]["sets"] == 3 and payload["mean"]["24"]["set"]["sets"] == 1


def test_the_table_has_one_row_per_set_and_request_and_consistent_columns(result):
    payload, table, _ = result
    assert "## 8 → 12" in table and "## 8 → 24" in table and "vru by behaviour, 8 → 12:" in table
    for block in table.split("\n\n"):
        rows = [line for line in block.splitlines() if line.startswith("|")]
        if rows:
            assert len({line.count("|") for line in rows}) == 1, block  # every row as wide as its header
    for name in ("arxiepiskopi1", "citr", "vru"):
        for kind in payload["kinds"]:
            assert f"| {name} (" in table and f"| {kind} |" in table
    assert table.count("| mean of 3 sets |") == len(payload["kinds"])
    # the header names the machine and the commit measured (a results file says where it came from)
    from model.host import machine_summary, source_commit

    header = table.splitlines()[0]
    assert payload["run"]["commit"] == source_commit() and f"commit {source_commit()}" in header
    assert f"machine {machine_summary()}" in header


def test_a_missing_set_is_skipped_saying_where_it_was_looked_for(tmp_path, result):
    folder, why = find_set("vru", tmp_path)
    assert folder is None and str(tmp_path / "vru") in why
    assert find_set("arxiepiskopi1", tmp_path)[0] is not None  # ships in the repository
    _, _, root = result
    groups = load_set("citr", root / "citr", 8, 12, max_agents=10 ** 6)
    assert sum(len(g.history) for g in groups) > 2 * 420 / 12  # a window may start at any frame, not every 12th


def test_each_seed_is_a_run_of_its_own_and_the_spread_is_over_them(result, tmp_path):
    payload, table, root = result
    rows = payload["sets"]["vru"]["horizons"]["12"]["rows"]
    for row in rows.values():
        ratios = np.asarray(row["seed_ratios"])
        assert ratios.shape == (len(SEEDS), 2)
        assert row["all"]["ade_ratio_sd"] == pytest.approx(ratios[:, 0].std())
        assert row["all"]["fde_ratio_sd"] == pytest.approx(ratios[:, 1].std())
    assert rows["set"]["seed_ratios"][0] != rows["set"]["seed_ratios"][1]  # the seeds draw other samples
    mean = payload["mean"]["12"]["set"]
    per_seed = np.mean([payload["sets"][n]["horizons"]["12"]["rows"]["set"]["seed_ratios"]
                        for n in ("arxiepiskopi1", "citr", "vru")], 0)
    assert mean["ade_ratio_sd"] == pytest.approx(per_seed[:, 0].std()) and mean["ade_ratio_sd"] > 0
    assert "± " in table
    # one seed alone gives what that seed gave among several
    out = tmp_path / "one.json"
    assert main(["eval", "--unseen", "--unseen-dir", str(root), "--max-agents", str(AGENTS), "--sets", "vru",
                 "--unseen-draw", str(DRAW), "--out", str(out), "--quiet", "--seeds", str(SEEDS[1])]) == 0
    alone = json.loads(out.read_text())["sets"]["vru"]["horizons"]["12"]["rows"]
    for label, row in alone.items():
        assert row["seed_ratios"] == [pytest.approx(rows[label]["seed_ratios"][1], rel=1e-12)]
        assert row["all"]["ade_ratio"] == pytest.approx(rows[label]["seed_ratios"][1][0], rel=1e-12)


def test_repeated_seeds_are_refused(tmp_path, capsys):
    assert main(["eval", "--unseen", "--unseen-dir", str(tmp_path), "--seeds", "1", "1", "--quiet"]) == 2
    assert "--seeds must differ" in capsys.readouterr().err
