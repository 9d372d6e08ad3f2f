"""A user's OpenStreetMap extract (``.osm`` / ``.osm.xml``) -> a SUMO network, cached.

``convert(osm, folder)`` checks the file (it exists, is XML with an ``<osm>`` root,
has nodes with lat/lon and at least one drivable ``highway=*`` way), then runs SUMO's
``netconvert`` from the eclipse-sumo wheel with sidewalks, crossings and traffic lights
guessed (:data:`NETCONVERT_OPTIONS`) and caches the result as
``folder/<stem>-<key>.net.xml``, the key a hash of the OSM file's bytes, the options
and the SUMO version: a second call with the same file reuses it, an edited file
converts again. From there the run is exactly a user ``--net`` run (demand from
randomTrips, static objects placed along its roads, the focus junction picked the same
way). Every problem is a ``SimError`` naming the file.
"""

from __future__ import annotations

import dataclasses
import hashlib
import os
import subprocess
import xml.etree.ElementTree as ET

from acoid_jax.sim.scenarios import SimError, sumo_home

OSM_SUFFIXES = (".osm", ".osm.xml")

# netconvert options for OSM input: the usual cleanup (geometry, roundabouts, ramps,
# clustered junctions), OSM traffic_signals nodes and guessed lights, sidewalks (up to
# 100 km/h roads) and crossings over them too: with netconvert's default 50 km/h limits
# an untagged secondary street (100 km/h in its OSM type map) gets neither, and on a
# 10x10 grid of such streets 288 of 343 random walks found no route. Then flat ground,
# and only edges some road user of ours can use (no railways, waterways, ...).
NETCONVERT_OPTIONS = (
    "--geometry.remove",
    "--roundabouts.guess",
    "--ramps.guess",
    "--junctions.join",
    "--tls.guess-signals",
    "--tls.discard-simple",
    "--tls.join",
    "--tls.guess",
    "--sidewalks.guess",
    "--sidewalks.guess.max-speed",  # main streets too (netconvert's default: <= 50 km/h)
    "28",
    "--osm.sidewalks",  # and the sidewalks the map itself tags
    "--crossings.guess",
    "--crossings.guess.speed-threshold",  # likewise: else no crossing over a main street
    "28",
    "--osm.elevation",
    "false",
    "--keep-edges.by-vclass",
    "passenger,pedestrian,bicycle,bus,truck",
    "--remove-edges.isolated",
    "--no-turnarounds.tls",
)

# highway=* values with a carriageway for cars (netconvert's OSM type map knows them).
DRIVABLE = frozenset(
    """motorway trunk primary secondary tertiary unclassified residential living_street
    service road motorway_link trunk_link primary_link secondary_link tertiary_link""".split()
)


def is_osm_name(path) -> bool:
    return str(path).lower().endswith(OSM_SUFFIXES)


def stem(path) -> str:
    """The file name without .osm / .osm.xml."""
    base = os.path.basename(str(path))
    for suffix in (".osm.xml", ".osm"):
        if base.lower().endswith(suffix):
            return base[: -len(suffix)] or "osm"
    return base


def check_osm(path) -> dict:
    """Counts {nodes, ways, drivable} of an OSM file; SimError when it is not usable."""
    path = os.fspath(path)
    if not is_osm_name(path):
        raise SimError(f"--osm needs a .osm or .osm.xml file, got {path}")
    if not os.path.isfile(path):
        raise SimError(f"OSM file not found: {path}")
    nodes = ways = drivable = 0
    root = None
    try:
        for event, el in ET.iterparse(path, events=("start", "end")):
            if event == "start":
                if root is None:
                    root = el.tag
                    if root != "osm":
                        raise SimError(
                            f"{path} is not an OpenStreetMap file (its root element is "
                            f"<{root}>, not <osm>)"
                        )
                continue
            if el.tag == "node":
                if el.get("lat") is not None and el.get("lon") is not None:
                    nodes += 1
                el.clear()
            elif el.tag == "way":
                ways += 1
                tags = {t.get("k"): t.get("v") for t in el.iter("tag")}
                if tags.get("highway") in DRIVABLE and len(el.findall("nd")) >= 2:
                    drivable += 1
                el.clear()
    except ET.ParseError as err:
        raise SimError(f"{path} is not valid XML ({err})") from None
    except (OSError, UnicodeDecodeError, ValueError) as err:
        raise SimError(f"cannot read OSM file {path}: {err}") from None
    if root is None:
        raise SimError(f"{path} is empty")
    if not nodes:
        raise SimError(f"{path} has no <node> with lat/lon: nothing to build a map from")
    if not ways:
        raise SimError(f"{path} has no <way> element: no roads to build a network from")
    if not drivable:
        raise SimError(
            f"{path} has {ways} way(s) but no drivable road (a <way> tagged highway=residential, "
            "secondary, primary, ... with two or more nodes)"
        )
    return {"nodes": nodes, "ways": ways, "drivable": drivable}


def osm_key(path) -> str:
    """12 hex digits over the OSM bytes, the netconvert options and the SUMO version."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    h.update("\0".join(NETCONVERT_OPTIONS).encode())
    h.update(_sumo_version().encode())
    return h.hexdigest()[:12]


def _sumo_version() -> str:
    try:
        from importlib.metadata import version

        return version("eclipse-sumo")
    except Exception:  # pragma: no cover - metadata missing
        return "unknown"


def net_path(osm, folder) -> str:
    """Where ``convert`` caches the network of ``osm`` in ``folder``."""
    return os.path.join(os.fspath(folder), f"{stem(osm)}-{osm_key(osm)}.net.xml")


def convert(osm, folder, *, log=None) -> str:
    """Path of the SUMO network of ``osm`` in ``folder`` (converted once, then reused)."""
    check_osm(osm)
    out = net_path(osm, folder)
    if os.path.isfile(out):
        if log:
            log(f"network: reusing {out}")
        return out
    home = sumo_home()
    import sumolib

    try:
        os.makedirs(os.fspath(folder), exist_ok=True)
    except OSError as err:
        raise SimError(f"cannot write to {folder}: {err.strerror or err}") from None
    tmp = out[: -len(".net.xml")] + ".tmp.net.xml"
    netconvert = sumolib.checkBinary("netconvert", os.path.join(home, "bin"))
    cmd = [netconvert, "--osm-files", os.path.abspath(os.fspath(osm)), *NETCONVERT_OPTIONS]
    cmd += ["--output-file", tmp]
    res = subprocess.run(cmd, capture_output=True, text=True)
    if res.returncode != 0 or not os.path.isfile(tmp):
        lines = (res.stderr or res.stdout).strip().splitlines()
        errs = [m for m in lines if "Error" in m] or lines[-1:]
        if os.path.exists(tmp):
            os.remove(tmp)
        raise SimError(f"netconvert failed on {osm}: {errs[-1] if errs else res.returncode}")
    edges = _drivable_edges(tmp)
    if not edges:
        os.remove(tmp)
        raise SimError(f"netconvert made no drivable road of {osm} (nothing left to simulate)")
    os.replace(tmp, out)
    if log:
        log(f"network: converted {osm} -> {out} ({edges} drivable edges)")
    return out


def _drivable_edges(net_file: str) -> int:
    """Non-internal edges with a lane a car may use."""
    n = 0
    for _ev, el in ET.iterparse(net_file):
        if el.tag == "edge" and el.get("function") is None:
            for lane in el.iter("lane"):
                allow, disallow = lane.get("allow"), lane.get("disallow") or ""
                if (allow is None or "passenger" in allow.split()) and "passenger" not in (
                    disallow.split()
                ):
                    n += 1
                    break
            el.clear()
    return n


def with_net(cfg, *, log=None):
    """The config with ``sim.net`` set to the converted ``sim.osm`` (cached beside the
    logs, in ``sim.logs``); the config itself when ``sim.osm`` is empty."""
    if not cfg.sim.osm:
        return cfg
    net = convert(cfg.sim.osm, cfg.sim.logs, log=log)
    return dataclasses.replace(cfg, sim=dataclasses.replace(cfg.sim, net=net))
