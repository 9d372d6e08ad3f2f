"""Foxglove's ``foxglove.SceneUpdate`` and ``foxglove.FrameTransforms`` JSON schemas and
message builders (the simulation's ``/scene`` channel, the evaluation scene of
``acoid_jax.io.coid_scene``).

Foxglove recognises a JSON channel by the schema name, with schema encoding
``jsonschema`` and message encoding ``json``. The official schema files live in the npm
package ``@foxglove/schemas`` (never a dependency here); the documents below are those
of version 2.1.0 structurally, key for key (titles, types, ``required`` lists, the
``oneOf``/``const`` enums, the unsigned ``time`` and the ``base64`` bytes field), less the
``description`` / ``$comment`` texts; ``tests/test_coid_scene.py`` pins them by hash.
Every array field of a SceneEntity is required, so the builder always emits them (empty).
"""

from __future__ import annotations

import json
import math

import numpy as np

from acoid_jax.io import jsontext


def _o(props: dict, title: str | None = None) -> dict:
    out = {"title": title} if title else {}
    return out | {"type": "object", "properties": props, "required": list(props)}


def _enum(title: str, *names: str) -> dict:
    return {"title": title, "oneOf": [{"title": n, "const": i} for i, n in enumerate(names)]}


def _a(items: dict) -> dict:
    return {"type": "array", "items": items}


_N, _I, _S, _B = {"type": "number"}, {"type": "integer"}, {"type": "string"}, {"type": "boolean"}
_U = {"type": "integer", "minimum": 0}  # uint32
_NSEC = {"type": "integer", "minimum": 0, "maximum": 999_999_999}
TIME = {
    "type": "object",
    "title": "time",
    "properties": {"sec": {"type": "integer", "minimum": 0}, "nsec": _NSEC},
}
DURATION = {"type": "object", "title": "duration", "properties": {"sec": _I, "nsec": _NSEC}}
VECTOR3 = _o({"x": _N, "y": _N, "z": _N}, "foxglove.Vector3")
POINT3 = _o({"x": _N, "y": _N, "z": _N}, "foxglove.Point3")
QUATERNION = _o({"x": _N, "y": _N, "z": _N, "w": _N}, "foxglove.Quaternion")
POSE = _o({"position": VECTOR3, "orientation": QUATERNION}, "foxglove.Pose")
COLOR = _o({"r": _N, "g": _N, "b": _N, "a": _N}, "foxglove.Color")
KEY_VALUE = _o({"key": _S, "value": _S}, "foxglove.KeyValuePair")
ARROW = _o(
    {
        "pose": POSE,
        "shaft_length": _N,
        "shaft_diameter": _N,
        "head_length": _N,
        "head_diameter": _N,
        "color": COLOR,
    },
    "foxglove.ArrowPrimitive",
)
CUBE = _o({"pose": POSE, "size": VECTOR3, "color": COLOR}, "foxglove.CubePrimitive")
SPHERE = _o({"pose": POSE, "size": VECTOR3, "color": COLOR}, "foxglove.SpherePrimitive")
CYLINDER = _o(
    {"pose": POSE, "size": VECTOR3, "bottom_scale": _N, "top_scale": _N, "color": COLOR},
    "foxglove.CylinderPrimitive",
)
LINE = _o(
    {
        "type": _enum("foxglove.LineType", "LINE_STRIP", "LINE_LOOP", "LINE_LIST"),
        "pose": POSE,
        "thickness": _N,
        "scale_invariant": _B,
        "points": _a(POINT3),
        "color": COLOR,
        "colors": _a(COLOR),
        "indices": _a(_U),
    },
    "foxglove.LinePrimitive",
)
TRIANGLES = _o(
    {"pose": POSE, "points": _a(POINT3), "color": COLOR, "colors": _a(COLOR), "indices": _a(_U)},
    "foxglove.TriangleListPrimitive",
)
TEXT = _o(
    {
        "pose": POSE,
        "billboard": _B,
        "font_size": _N,
        "scale_invariant": _B,
        "color": COLOR,
        "text": _S,
    },
    "foxglove.TextPrimitive",
)
MODEL = _o(
    {
        "pose": POSE,
        "scale": VECTOR3,
        "color": COLOR,
        "override_color": _B,
        "url": _S,
        "media_type": _S,
        "data": {"type": "string", "contentEncoding": "base64"},  # bytes
    },
    "foxglove.ModelPrimitive",
)
ENTITY = _o(
    {
        "timestamp": TIME,
        "frame_id": _S,
        "id": _S,
        "lifetime": DURATION,
        "frame_locked": _B,
        "metadata": _a(KEY_VALUE),
        "arrows": _a(ARROW),
        "cubes": _a(CUBE),
        "spheres": _a(SPHERE),
        "cylinders": _a(CYLINDER),
        "lines": _a(LINE),
        "triangles": _a(TRIANGLES),
        "texts": _a(TEXT),
        "models": _a(MODEL),
    },
    "foxglove.SceneEntity",
)
DELETION = _o(
    {
        "timestamp": TIME,
        "type": _enum("foxglove.SceneEntityDeletionType", "MATCHING_ID", "ALL"),
        "id": _S,
    },
    "foxglove.SceneEntityDeletion",
)
SCENE_UPDATE_SCHEMA = _o(
    {"deletions": _a(DELETION), "entities": _a(ENTITY)}, "foxglove.SceneUpdate"
)
FRAME_TRANSFORM = _o(
    {
        "timestamp": TIME,
        "parent_frame_id": _S,
        "child_frame_id": _S,
        "translation": VECTOR3,
        "rotation": QUATERNION,
    },
    "foxglove.FrameTransform",
)
FRAME_TRANSFORMS_SCHEMA = _o({"transforms": _a(FRAME_TRANSFORM)}, "foxglove.FrameTransforms")
SCHEMAS = {
    "foxglove.SceneUpdate": SCENE_UPDATE_SCHEMA,
    "foxglove.FrameTransforms": FRAME_TRANSFORMS_SCHEMA,
}


def stamp(ns: int) -> dict:
    return {"sec": int(ns // 1_000_000_000), "nsec": int(ns % 1_000_000_000)}


def pose(x: float, y: float, z: float, yaw: float) -> dict:
    """Foxglove pose for a z-up heading: quaternion (0, 0, sin(yaw/2), cos(yaw/2))."""
    return {
        "position": {"x": round(x, 3), "y": round(y, 3), "z": round(z, 3)},
        "orientation": {
            "x": 0.0,
            "y": 0.0,
            "z": round(math.sin(yaw / 2), 5),
            "w": round(math.cos(yaw / 2), 5),
        },
    }


def entity(ns: int, ident: str, frame_id: str = "map", **prims) -> dict:
    """A SceneEntity with every array field present; ``prims`` fills some of them."""
    out = {
        "timestamp": stamp(ns),
        "frame_id": frame_id,
        "id": ident,
        "lifetime": {"sec": 0, "nsec": 0},  # until replaced by the next update of this id
        "frame_locked": False,
        "metadata": [],
    }
    for key in ("arrows", "cubes", "spheres", "cylinders", "lines", "triangles", "texts", "models"):
        out[key] = prims.get(key, [])
    return out


def _color(rgb, a: float) -> dict:
    return {
        "r": round(float(rgb[0]), 3),
        "g": round(float(rgb[1]), 3),
        "b": round(float(rgb[2]), 3),
        "a": a,
    }


def scene_update(
    ns: int,
    xy: np.ndarray,
    yaw: np.ndarray,
    size: np.ndarray,
    rgb: np.ndarray,
    seen: np.ndarray,
    vids: list,
    poses: np.ndarray,
    fov_deg: float,
    range_m: float,
    static: np.ndarray | None = None,
) -> dict:
    """One SceneUpdate: every given object a cube (opaque when some equipped vehicle detects
    it, ``seen[N]`` bool), every equipped vehicle an arrow, a label and its FOV wedge.
    Cubes flagged in ``static[N]`` go to the entity "static", the rest to "moving"; with
    no static cube given, no "static" entity is sent and Foxglove keeps the last one.
    Shapes: xy[N,2], yaw[N], size[N,3], rgb[N,3], poses[V,4]."""
    rows, is_static = _cube_rows(xy, yaw, size, rgb, seen, static)
    cubes = [
        {
            "pose": {
                "position": {"x": x, "y": y, "z": z},
                "orientation": {"x": 0.0, "y": 0.0, "z": a, "w": b},
            },
            "size": {"x": sx, "y": sy, "z": sz},
            "color": {"r": r, "g": g, "b": bl, "a": al},
        }
        for x, y, z, a, b, sx, sy, sz, r, g, bl, al in rows
    ]
    moving = [c for c, st in zip(cubes, is_static, strict=True) if not st]
    fixed = [c for c, st in zip(cubes, is_static, strict=True) if st] if is_static.any() else None
    return _update(ns, moving, fixed, vids, poses, fov_deg, range_m)


def scene_update_json(
    ns: int,
    xy: np.ndarray,
    yaw: np.ndarray,
    size: np.ndarray,
    rgb: np.ndarray,
    seen: np.ndarray,
    vids: list,
    poses: np.ndarray,
    fov_deg: float,
    range_m: float,
    static: np.ndarray | None = None,
) -> bytes:
    """``scene_update`` encoded as compact JSON: the bytes of
    ``json.dumps(scene_update(...), separators=(",", ":"), allow_nan=False)``, with the
    cubes, the bulk of the message, written by ``jsontext`` from NumPy arrays instead of
    ~10 nested dicts each walked by the encoder."""
    args = (ns, xy, yaw, size, rgb, seen, vids, poses, fov_deg, range_m, static)
    n = len(xy)
    sz, col = np.round(size, 2), np.round(rgb, 2)
    two = np.column_stack(  # the 2-decimal numbers, in cube order minus the quaternion
        [
            np.round(xy[:, 0], 2),
            np.round(xy[:, 1], 2),
            np.round(size[:, 2] / 2, 2),
            sz,
            col,
            np.where(seen, 1.0, 0.35),
        ]
    )
    four = np.column_stack([np.round(np.sin(yaw / 2), 4), np.round(np.cos(yaw / 2), 4)])
    c2, c4 = jsontext.cells(two.ravel(), 2), jsontext.cells(four.ravel(), 4)
    if c2 is None or c4 is None:  # out of the exact range: the plain encoder
        return _dumps(scene_update(*args))
    c2, c4 = c2.reshape(n, 10, c2.shape[1]), c4.reshape(n, 2, c4.shape[1])
    cols = [c2[:, 0], c2[:, 1], c2[:, 2], c4[:, 0], c4[:, 1], *(c2[:, k] for k in range(3, 10))]
    parts = []
    for text, c in zip(_CUBE_TEXT, cols, strict=False):
        parts += [text, c]
    block = jsontext.rows([*parts, _CUBE_TEXT[-1]], n)
    is_static = np.zeros(n, dtype=bool) if static is None else np.asarray(static, dtype=bool)
    texts = {"\x00moving\x00": jsontext.join(block[~is_static])}
    fixed = None
    if is_static.any():
        fixed = ["\x00static\x00"]
        texts["\x00static\x00"] = jsontext.join(block[is_static])
    out = _dumps(_update(ns, ["\x00moving\x00"], fixed, vids, poses, fov_deg, range_m))
    for key, text in texts.items():
        token = b"[" + json.dumps(key).encode() + b"]"
        if out.count(token) != 1:  # a vehicle id spelling the placeholder
            return _dumps(scene_update(*args))
        out = out.replace(token, b"[" + text + b"]")
    return out


# The constant text around the 12 numbers of one cube (no spaces: see jsontext).
_CUBE_TEXT = [
    b'{"pose":{"position":{"x":',
    b',"y":',
    b',"z":',
    b'},"orientation":{"x":0.0,"y":0.0,"z":',
    b',"w":',
    b'}},"size":{"x":',
    b',"y":',
    b',"z":',
    b'},"color":{"r":',
    b',"g":',
    b',"b":',
    b',"a":',
    b"}}",
]


def _dumps(msg: dict) -> bytes:
    return json.dumps(msg, separators=(",", ":"), allow_nan=False).encode()


def _cube_rows(xy, yaw, size, rgb, seen, static) -> tuple[list, np.ndarray]:
    """Rounded cube values (x, y, z, qz, qw, sx, sy, sz, r, g, b, a) as Python floats."""
    # Vectorised rounding, then plain Python lists: this runs for every scene message.
    px, py = np.round(xy[:, 0], 2).tolist(), np.round(xy[:, 1], 2).tolist()
    pz = np.round(size[:, 2] / 2, 2).tolist()
    qz, qw = np.round(np.sin(yaw / 2), 4).tolist(), np.round(np.cos(yaw / 2), 4).tolist()
    sz = np.round(size, 2)
    col = np.round(rgb, 2)
    alpha = np.where(seen, 1.0, 0.35).tolist()
    rows = list(
        zip(
            px,
            py,
            pz,
            qz,
            qw,
            *(sz[:, k].tolist() for k in range(3)),
            *(col[:, k].tolist() for k in range(3)),
            alpha,
            strict=True,
        )
    )
    is_static = np.zeros(len(rows), dtype=bool) if static is None else np.asarray(static)
    return rows, is_static


def _update(ns, moving: list, fixed: list | None, vids, poses, fov_deg, range_m) -> dict:
    arrows, texts, lines = [], [], []
    half = math.radians(min(fov_deg, 359.0)) / 2
    for vid, (x, y, _z, h) in zip(vids, poses.tolist(), strict=True):
        arrows.append(
            {
                "pose": pose(x, y, 2.0, h),
                "shaft_length": 3.0,
                "shaft_diameter": 0.4,
                "head_length": 1.5,
                "head_diameter": 1.0,
                "color": _color((1.0, 0.2, 0.1), 1.0),
            }
        )
        texts.append(
            {
                "pose": pose(x, y, 4.0, 0.0),
                "billboard": True,
                "font_size": 14.0,
                "scale_invariant": True,
                "color": _color((1.0, 1.0, 1.0), 1.0),
                "text": vid,
            }
        )
        angles = np.linspace(h - half, h + half, 9)
        arc = [
            {
                "x": round(x + range_m * math.cos(t), 2),
                "y": round(y + range_m * math.sin(t), 2),
                "z": 0.1,
            }
            for t in angles
        ]
        origin = {"x": round(x, 2), "y": round(y, 2), "z": 0.1}
        lines.append(
            {
                "type": 0,
                "pose": pose(0.0, 0.0, 0.0, 0.0),
                "thickness": 2.0,
                "scale_invariant": True,
                "points": [origin, *arc, origin],
                "color": _color((1.0, 0.8, 0.1), 0.6),
                "colors": [],
                "indices": [],
            }
        )
    ents = [entity(ns, "moving", cubes=moving)]
    if fixed is not None:
        ents.append(entity(ns, "static", cubes=fixed))
    ents.append(entity(ns, "equipped", arrows=arrows, texts=texts, lines=lines))
    return {"deletions": [], "entities": ents}
