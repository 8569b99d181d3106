"""Foxglove-native views of a cycle (JSON encoding with the foxglove.* JSON schemas).

The full cycle record goes to its own CDR channel; these views only let the Foxglove 3D and
Log panels show the arm without any configuration. Messages are built from preformatted
templates, one `str.format` each, because JSON-encoding nested dicts per cycle costs several
times more writer CPU (and GIL time taken from the control loop).
"""

from __future__ import annotations

import json

import numpy as np

from softarmd.recording.layout import CycleLayout

WORLD_FRAME = "world"


def _time(desc: str) -> dict:
    nsec = {"type": "integer", "minimum": 0, "maximum": 999_999_999}
    return {
        "type": "object",
        "title": "time",
        "properties": {"sec": {"type": "integer", "minimum": 0}, "nsec": nsec},
        "description": desc,
    }


def _obj(title: str, desc: str, keys: str) -> dict:
    props = {k: {"type": "number"} for k in keys}
    return {"title": title, "description": desc, "type": "object", "properties": props}


def _vec3(desc: str) -> dict:
    return _obj("foxglove.Vector3", desc, "xyz")


def _quat(desc: str) -> dict:
    return _obj("foxglove.Quaternion", desc, "xyzw")


_FRAME_TRANSFORM = {
    "title": "foxglove.FrameTransform",
    "description": "A transform between two reference frames in 3D space",
    "type": "object",
    "properties": {
        "timestamp": _time("Timestamp of transform"),
        "parent_frame_id": {"type": "string", "description": "Name of the parent frame"},
        "child_frame_id": {"type": "string", "description": "Name of the child frame"},
        "translation": _vec3("Translation component of the transform"),
        "rotation": _quat("Rotation component of the transform"),
    },
}

SCHEMAS: dict[str, dict] = {
    "foxglove.FrameTransforms": {
        "title": "foxglove.FrameTransforms",
        "description": "An array of FrameTransform messages",
        "type": "object",
        "properties": {"transforms": {"type": "array", "items": _FRAME_TRANSFORM}},
    },
    "foxglove.PoseInFrame": {
        "title": "foxglove.PoseInFrame",
        "description": "A timestamped pose for an object or reference frame in 3D space",
        "type": "object",
        "properties": {
            "timestamp": _time("Timestamp of pose"),
            "frame_id": {"type": "string", "description": "Frame of reference for pose"},
            "pose": {
                "title": "foxglove.Pose",
                "description": "Pose in 3D space",
                "type": "object",
                "properties": {
                    "position": _vec3("Point denoting position in 3D space"),
                    "orientation": _quat("Quaternion denoting orientation in 3D space"),
                },
            },
        },
    },
    "foxglove.Log": {
        "title": "foxglove.Log",
        "description": "A log message",
        "type": "object",
        "properties": {
            "timestamp": _time("Timestamp of log message"),
            "level": {
                "type": "integer",
                "description": "0 unknown, 1 debug, 2 info, 3 warning, 4 error, 5 fatal",
            },
            "message": {"type": "string"},
            "name": {"type": "string", "description": "Process or node name"},
            "file": {"type": "string"},
            "line": {"type": "integer", "minimum": 0},
        },
    },
}


def schema_bytes(name: str) -> bytes:
    return json.dumps(SCHEMAS[name], separators=(",", ":")).encode()


def _fmt_str(s: str) -> str:
    """A JSON string literal safe to embed in a str.format template."""
    return json.dumps(s).replace("{", "{{").replace("}", "}}")


_XYZ = '{{"x":{%d:.9g},"y":{%d:.9g},"z":{%d:.9g}}}'
_XYZW = '{{"x":{%d:.9g},"y":{%d:.9g},"z":{%d:.9g},"w":{%d:.9g}}}'
_STAMP = '"timestamp":{{"sec":{0:d},"nsec":{1:d}}}'


def _pose_template() -> str:
    return (
        "{{"
        + _STAMP
        + f',"frame_id":{_fmt_str(WORLD_FRAME)},"pose":{{{{"position":'
        + _XYZ % (2, 3, 4)
        + ',"orientation":'
        + _XYZW % (5, 6, 7, 8)
        + "}}}}"
    )


class FoxgloveViews:
    """Encodes batches of cycle records as FrameTransforms and tip / desired-tip poses."""

    def __init__(self, layout: CycleLayout) -> None:
        self._n = layout.n_bodies
        parts = []
        for i, name in enumerate(layout.body_names):
            b = 2 + 7 * i
            parts.append(
                "{{" + _STAMP + f',"parent_frame_id":{_fmt_str(WORLD_FRAME)},'
                f'"child_frame_id":{_fmt_str(name)},"translation":'
                + _XYZ % (b, b + 1, b + 2)
                + ',"rotation":'
                + _XYZW % (b + 3, b + 4, b + 5, b + 6)
                + "}}"
            )
        self._tf = '{{"transforms":[' + ",".join(parts) + "]}}"
        self._pose = _pose_template()

    def encode(
        self, recs: np.ndarray, log_time_ns: np.ndarray
    ) -> list[tuple[bytes | None, bytes | None, bytes | None]]:
        """Per record: (transforms, tip pose, desired tip pose); None where a value is not
        finite (mocap dropout, no reference yet), since JSON has no NaN."""
        k = len(recs)
        pos = recs["body_position"]
        quat = recs["body_quat_xyzw"]
        tf_vals = np.concatenate([pos, quat], axis=2).reshape(k, 7 * self._n)
        tf_ok = np.isfinite(tf_vals).all(axis=1)
        tip_quat = quat[:, -1, :].copy()
        tip_quat[~np.isfinite(tip_quat).all(axis=1)] = (0.0, 0.0, 0.0, 1.0)
        tip_vals = np.concatenate([recs["x"], tip_quat], axis=1)
        tip_ok = np.isfinite(recs["x"]).all(axis=1)
        des_vals = np.concatenate([recs["x_d"], np.tile((0.0, 0.0, 0.0, 1.0), (k, 1))], axis=1)
        des_ok = np.isfinite(recs["x_d"]).all(axis=1)
        sec = (log_time_ns // 1_000_000_000).tolist()
        nsec = (log_time_ns % 1_000_000_000).tolist()
        out = []
        tf_f, pose_f = self._tf.format, self._pose.format
        for i, (tv, tok, pv, pok, dv, dok) in enumerate(
            zip(
                tf_vals.tolist(),
                tf_ok.tolist(),
                tip_vals.tolist(),
                tip_ok.tolist(),
                des_vals.tolist(),
                des_ok.tolist(),
                strict=True,
            )
        ):
            s, ns = sec[i], nsec[i]
            out.append(
                (
                    tf_f(s, ns, *tv).encode() if tok else None,
                    pose_f(s, ns, *pv).encode() if pok else None,
                    pose_f(s, ns, *dv).encode() if dok else None,
                )
            )
        return out
