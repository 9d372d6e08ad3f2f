"""The user's own map end to end (issue 14 part 3): a small OpenStreetMap file written
here -> netconvert -> SUMO runs -> pair dataset -> a tiny checkpoint evaluated on it (the
metrics table), all in-process with tiny sizes; malformed OSM files give one ``error:``
line and exit 2 with nothing written.
"""

from __future__ import annotations

import math
import os
import random

import jax
import pytest

from acoid_jax import checkpoint, config, dataset, evaluate, model, simulate
from acoid_jax.sim import osm

LAT0, LON0 = 48.1370, 11.5750
KINDS = ("secondary", "residential", "tertiary", "residential")


def write_osm(path, rows=3, cols=3, spacing=100.0, jitter=0.0, seed=0) -> str:
    """An OSM XML file of a rows x cols street grid (rows + cols named ways tagged
    highway=secondary / tertiary / residential, lanes=2 on the secondary ones) and one
    highway=traffic_signals node at the middle junction."""
    rnd = random.Random(seed)
    dlat = 1 / 111_320.0
    dlon = 1 / (111_320.0 * math.cos(math.radians(LAT0)))

    def nid(r, c):
        return 1000 + r * cols + c

    lines = [
        '<?xml version="1.0" encoding="UTF-8"?>',
        '<osm version="0.6" generator="acoid_jax tests">',
        f'  <bounds minlat="{LAT0 - 0.001:.7f}" minlon="{LON0 - 0.001:.7f}" '
        f'maxlat="{LAT0 + rows * spacing * dlat:.7f}" '
        f'maxlon="{LON0 + cols * spacing * dlon:.7f}"/>',
    ]
    signal = nid(rows // 2, cols // 2)
    for r in range(rows):
        for c in range(cols):
            y = r * spacing + rnd.uniform(-jitter, jitter)
            x = c * spacing + rnd.uniform(-jitter, jitter)
            node = (
                f'  <node id="{nid(r, c)}" lat="{LAT0 + y * dlat:.7f}" lon="{LON0 + x * dlon:.7f}"'
            )
            if nid(r, c) == signal:
                lines += [node + ">", '    <tag k="highway" v="traffic_signals"/>', "  </node>"]
            else:
                lines.append(node + "/>")
    ways = [
        ([nid(r, c) for c in range(cols)], KINDS[r % 4], f"Row Street {r}") for r in range(rows)
    ]
    ways += [
        ([nid(r, c) for r in range(rows)], KINDS[(c + 1) % 4], f"Column Avenue {c}")
        for c in range(cols)
    ]
    for w, (nds, kind, name) in enumerate(ways, start=1):
        lines.append(f'  <way id="{w}" version="1">')
        lines += [f'    <nd ref="{n}"/>' for n in nds]
        lines += [f'    <tag k="highway" v="{kind}"/>', f'    <tag k="name" v="{name}"/>']
        if kind == "secondary":
            lines.append('    <tag k="lanes" v="2"/>')
        lines.append("  </way>")
    lines.append("</osm>")
    with open(path, "w") as f:
        f.write("\n".join(lines) + "\n")
    return str(path)


BAD = {
    "not_xml.osm": (b"this is not XML at all", "is not valid XML"),
    "empty.osm": (b"", "is not valid XML"),
    "no_ways.osm": (b'<osm version="0.6"><node id="1" lat="48.1" lon="11.5"/></osm>', "no <way>"),
    "footpaths.osm.xml": (
        b'<osm><node id="1" lat="48.1" lon="11.5"/><node id="2" lat="48.2" lon="11.5"/>'
        b'<way id="3"><nd ref="1"/><nd ref="2"/><tag k="building" v="yes"/></way></osm>',
        "no drivable road",
    ),
    "sumo_net.osm": (b'<net version="1.20"></net>', "not an OpenStreetMap file"),
    "truncated.osm": (
        b'<osm version="0.6"><node id="1" lat="48.1" lon="11.5"/><way id="2"',
        "valid XML",
    ),
}


def _one_error_line(capsys, needle):
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and needle in err[0], err


@pytest.mark.parametrize("name", [*BAD, "missing.osm", "wrong_suffix.txt"])
def test_malformed_osm_is_one_error_line(tmp_path, capsys, name):
    path = tmp_path / name
    if name in BAD:
        path.write_bytes(BAD[name][0])
    needle = {"missing.osm": "OSM file not found", "wrong_suffix.txt": ".osm or .osm.xml"}
    needle = needle.get(name) or BAD[name][1]
    out = tmp_path / "out"
    assert simulate.main(["--osm", str(path), "--out", str(out), "--no-progress"]) == 2
    _one_error_line(capsys, needle)
    assert not out.exists()  # nothing written
    if name == "wrong_suffix.txt":
        return
    logs = tmp_path / "logs"
    argv = ["--sim.osm", str(path), "--sim.logs", str(logs), "--data.cache", str(tmp_path / "c")]
    assert dataset.main(argv) == 2  # the config route
    _one_error_line(capsys, needle)
    assert not logs.exists() and not (tmp_path / "c").exists()


def test_config_rules_for_sim_osm():
    with pytest.raises(config.ConfigError, match="sim.osm: must be a .osm"):
        config.apply_overrides(config.Config(), ["--sim.osm", "city.pbf"])
    with pytest.raises(config.ConfigError, match="give one network"):
        config.apply_overrides(config.Config(), ["--sim.osm", "a.osm", "--sim.net", "b.net.xml"])


def test_convert_is_cached_by_content(tmp_path):
    src = write_osm(tmp_path / "town.osm")
    said = []
    net = osm.convert(src, tmp_path / "nets", log=said.append)
    assert os.path.basename(net) == f"town-{osm.osm_key(src)}.net.xml" and "converted" in said[0]
    assert osm.convert(src, tmp_path / "nets", log=said.append) == net and "reusing" in said[1]
    write_osm(src, rows=3, cols=4)  # edited: another key, converted again
    assert osm.convert(src, tmp_path / "nets") != net
    with open(net) as f:
        text = f.read()
    # the OSM traffic_signals node became a light; sidewalks and crossings were guessed
    assert "<tlLogic" in text and 'function="crossing"' in text and 'allow="pedestrian"' in text


def test_osm_to_metrics_table(tmp_path, capsys):
    """simulate --osm, then dataset --sim.osm and evaluate a tiny checkpoint on it."""
    src = write_osm(tmp_path / "town.osm")
    sim_out = tmp_path / "sim"
    argv = ["--osm", src, "--seconds", "2", "--warmup", "5", "--out", str(sim_out)]
    assert simulate.main([*argv, "--no-progress", "--no-pipeline", "--equipped", "3"]) == 0
    out = capsys.readouterr().out
    stem = f"town-{osm.osm_key(src)}"
    assert f"{stem}_s0.mcap: 20 frames" in out, out
    assert (sim_out / f"{stem}.net.xml").is_file() and (sim_out / f"{stem}_s0.mcap").is_file()

    logs, cache = tmp_path / "logs", tmp_path / "cache"
    argv = ["--sim.osm", src, "--sim.seconds", "6", "--sim.workers", "1"]  # name: the map
    argv += ["--sim.logs", str(logs), "--data.cache", str(cache)]
    argv += ["--data.train_seeds", "0", "--data.val_seeds", "1", "--data.test_seeds", "2"]
    argv += ["--data.window", "3", "--data.slots", "12"]
    assert dataset.main(argv) == 0
    out = capsys.readouterr().out
    assert "network: converted" in out and "simulating 3 run(s)" in out
    folder = out.strip().splitlines()[-1].removeprefix("dataset: ")
    assert os.path.basename(folder).startswith("town-")
    assert sorted(p.name for p in logs.glob("*.mcap")) == [
        f"{stem}-s{s}-6s-camera-10hz.mcap" for s in range(3)
    ]
    splits, manifest = evaluate.load_splits(folder, ["train", "val", "test"])
    assert all(d.size > 0 and d.ego_pose.shape == (d.size, 4) for d in splits.values())

    mcfg = config.ModelConfig(in_proj=16, width=16, heads=2, layers=1)
    cfg = config.update(config.Config(model=mcfg), "data", "window", 3)
    feat = int(splits["test"].ego.feat.shape[-1])
    params = model.init(jax.random.key(0), mcfg, feat)
    meta = {"config": config.to_dict(cfg), "feat_dim": feat, "step": 0, "manifest_hash": ""}
    checkpoint.save(tmp_path / "ck.npz", {"params": params}, meta)
    argv = ["--checkpoint", str(tmp_path / "ck.npz"), "--data", folder, "--batch", "16"]
    argv += [
        "--budget",
        "2",
        "--rounds",
        "2",
        "--policy",
        "ours",
        "--out",
        str(tmp_path / "m.json"),
    ]
    assert evaluate.main(argv) == 0
    out = capsys.readouterr().out
    assert "| policy | precision | recall | F1 | BIS |" in out and "| ours |" in out
    assert (tmp_path / "m.json").is_file()
