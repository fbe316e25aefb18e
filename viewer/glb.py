"""Unlit, flat-lit triangle meshes as binary glTF (GLB) for viser's `add_glb`.

Why: in software WebGL (SwiftShader: headless CI, machines without a GPU) a playback frame is
spent filling pixels, and viser's meshes all use three.js's MeshStandardMaterial, whose fragment
shader evaluates a physically based BRDF for every light at every pixel. The buildings, drawn
flat-shaded under one fixed key light plus an ambient term, look the same when that lighting is
evaluated once per face here and stored as the face's colour: a glTF material with the
KHR_materials_unlit extension becomes three.js's MeshBasicMaterial (a colour fetch per pixel).

Frames and units: vertices are in the viewer's world frame (z up) [m], written as they are (glTF's
y-up convention is not applied: viser places a GLB's nodes in its own frame, untransformed).
Colours: sRGB 0-255 in, stored linear (glTF vertex colours are linear; three.js converts back).
"""

from __future__ import annotations

import json
import struct

import numpy as np

GLB_MAGIC = 0x46546C67  # "glTF"
CHUNK_JSON = 0x4E4F534A
CHUNK_BIN = 0x004E4942
FLOAT, UNSIGNED_BYTE, UNSIGNED_INT = 5126, 5121, 5125
ARRAY_BUFFER, ELEMENT_ARRAY_BUFFER = 34962, 34963


def srgb_to_linear(rgb) -> np.ndarray:
    """sRGB components 0-255 (..., 3) -> linear 0-1."""
    c = np.asarray(rgb, float) / 255.0
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def face_shade(vertices: np.ndarray, faces: np.ndarray, light_direction, ambient: float, diffuse: float) -> np.ndarray:
    """(F,) Lambert factor of each triangle: ambient + diffuse * max(0, n . l), n the face's unit
    normal (counter-clockwise winding seen from outside), l the unit direction towards the light."""
    v = np.asarray(vertices, float)
    f = np.asarray(faces, np.int64)
    n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
    light = np.asarray(light_direction, float)
    light = light / np.linalg.norm(light)
    return ambient + diffuse * np.maximum(n @ light, 0.0)


def flat_lit_glb(vertices: np.ndarray, faces: np.ndarray, face_rgb, light_direction, *, ambient: float = 0.55,
                 diffuse: float = 0.45, opacity: float = 1.0) -> bytes:
    """A GLB of one unlit triangle mesh whose every face carries its colour face_rgb ((F, 3) or
    (3,) sRGB 0-255) times its Lambert factor (`face_shade`, clipped to white), front faces only;
    opacity < 1 makes it alpha-blended. Vertices are duplicated per face (flat colours)."""
    v = np.asarray(vertices, np.float64).reshape(-1, 3)
    f = np.asarray(faces, np.int64).reshape(-1, 3)
    if len(f) == 0:
        raise ValueError("flat_lit_glb needs at least one face")
    if f.min() < 0 or f.max() >= len(v):
        raise ValueError("face index out of range")
    base = srgb_to_linear(np.broadcast_to(np.asarray(face_rgb, float), (len(f), 3)))
    lit = np.clip(base * face_shade(v, f, light_direction, ambient, diffuse)[:, None], 0.0, 1.0)
    pos = v[f.reshape(-1)].astype(np.float32)                      # (3F, 3)
    col = np.empty((len(pos), 4), np.uint8)
    col[:, :3] = np.repeat(np.round(255.0 * lit).astype(np.uint8), 3, axis=0)
    col[:, 3] = 255
    idx = np.arange(len(pos), dtype=np.uint32)
    blobs = [pos.tobytes(), col.tobytes(), idx.tobytes()]
    offsets = np.concatenate([[0], np.cumsum([len(b) for b in blobs])]).tolist()  # each a multiple of 4
    gltf = {
        "asset": {"version": "2.0", "generator": "sutm viewer"},
        "extensionsUsed": ["KHR_materials_unlit"],
        "scene": 0,
        "scenes": [{"nodes": [0]}],
        "nodes": [{"mesh": 0}],
        "meshes": [{"primitives": [{"attributes": {"POSITION": 0, "COLOR_0": 1}, "indices": 2, "material": 0,
                                    "mode": 4}]}],
        "materials": [{
            "pbrMetallicRoughness": {"baseColorFactor": [1.0, 1.0, 1.0, float(opacity)], "metallicFactor": 0.0,
                                     "roughnessFactor": 1.0},
            "extensions": {"KHR_materials_unlit": {}},
            "alphaMode": "BLEND" if opacity < 1.0 else "OPAQUE",
            "doubleSided": False,
        }],
        "buffers": [{"byteLength": offsets[-1]}],
        "bufferViews": [
            {"buffer": 0, "byteOffset": offsets[0], "byteLength": len(blobs[0]), "target": ARRAY_BUFFER},
            {"buffer": 0, "byteOffset": offsets[1], "byteLength": len(blobs[1]), "target": ARRAY_BUFFER},
            {"buffer": 0, "byteOffset": offsets[2], "byteLength": len(blobs[2]), "target": ELEMENT_ARRAY_BUFFER},
        ],
        "accessors": [
            {"bufferView": 0, "componentType": FLOAT, "count": len(pos), "type": "VEC3",
             "min": pos.min(axis=0).tolist(), "max": pos.max(axis=0).tolist()},
            {"bufferView": 1, "componentType": UNSIGNED_BYTE, "normalized": True, "count": len(col), "type": "VEC4"},
            {"bufferView": 2, "componentType": UNSIGNED_INT, "count": len(idx), "type": "SCALAR"},
        ],
    }
    js = json.dumps(gltf, separators=(",", ":")).encode()
    js += b" " * (-len(js) % 4)
    binary = b"".join(blobs)
    binary += b"\0" * (-len(binary) % 4)
    total = 12 + 8 + len(js) + 8 + len(binary)
    return (struct.pack("<III", GLB_MAGIC, 2, total) + struct.pack("<II", len(js), CHUNK_JSON) + js
            + struct.pack("<II", len(binary), CHUNK_BIN) + binary)


def read_glb(data: bytes) -> tuple[dict, bytes]:
    """(glTF JSON, BIN chunk) of a GLB (for tests and checks; validates the header and chunks)."""
    magic, version, total = struct.unpack_from("<III", data, 0)
    if magic != GLB_MAGIC or version != 2 or total != len(data):
        raise ValueError("not a GLB 2.0 file of this length")
    n_js, kind = struct.unpack_from("<II", data, 12)
    if kind != CHUNK_JSON:
        raise ValueError("first GLB chunk is not JSON")
    gltf = json.loads(data[20:20 + n_js])
    n_bin, kind = struct.unpack_from("<II", data, 20 + n_js)
    if kind != CHUNK_BIN:
        raise ValueError("second GLB chunk is not BIN")
    return gltf, data[28 + n_js:28 + n_js + n_bin]
