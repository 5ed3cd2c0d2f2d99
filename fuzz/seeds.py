#!/usr/bin/env python3
"""Fills fuzz/corpus/<target>/ with seed inputs made from real files (see README.md, "Seeds").

Standard library only. Real data is read from ../shared/data relative to the workspace (or
$METAVIEW_DATA); without it there are just fewer seeds. Every seed is at most 1 MiB (the runs'
-max_len). Each seed starts with the target's mode bytes (see the header of each
fuzz_targets/<target>.rs).
"""

import hashlib
import json
import os
import random
import shutil
import struct
import subprocess
import sys
import tempfile
import zlib
from pathlib import Path

FUZZ = Path(__file__).resolve().parent
WS = FUZZ.parent
DATA = Path(os.environ.get("METAVIEW_DATA", WS.parent / "shared" / "data"))
MAX = 1 << 20
COUNTS = {}


def put(target, name, data):
    if len(data) > MAX:
        print(f"  skip {target}/{name}: {len(data)} bytes > 1 MiB", file=sys.stderr)
        return
    d = FUZZ / "corpus" / target
    d.mkdir(parents=True, exist_ok=True)
    (d / f"seed-{name}").write_bytes(data)
    COUNTS[target] = COUNTS.get(target, 0) + 1


def sha(*parts):
    h = hashlib.sha256()
    for p in parts:
        h.update(p)
    return h.hexdigest()


def safetensors(tensors, metadata):
    """tensors: [(name, dtype, shape, bytes)] in data order."""
    header, data, off = {}, b"", 0
    for name, dtype, shape, raw in tensors:
        header[name] = {"dtype": dtype, "shape": shape, "data_offsets": [off, off + len(raw)]}
        data += raw
        off += len(raw)
    header["__metadata__"] = metadata
    hb = json.dumps(header, separators=(",", ":")).encode()
    hb += b" " * (-len(hb) % 8)
    return struct.pack("<Q", len(hb)) + hb + data


def f32s(values):
    return b"".join(struct.pack("<f", v) for v in values)


def u32s(values):
    return b"".join(struct.pack("<I", v) for v in values)


# ---------------------------------------------------------------------------------------------
# The native weights file (runtime/core/src/native/format.rs) for a tiny architecture.

def tiny_weights():
    image, blocks, filters, moves, emb, fusion, hidden = 8, 1, 1, 25, 1, 1, 1
    side = image >> blocks
    payload = (9 * filters + filters + moves * emb + emb + fusion * (filters * side * side + emb) + fusion
               + 3 * hidden * fusion + 3 * hidden + 3 * hidden * hidden + 3 * hidden + moves * hidden + moves)
    words = b"MVWT" + u32s([1, 0, image, blocks, filters, moves, emb, fusion, hidden, payload])
    words += f32s([((i % 7) - 3) * 0.05 for i in range(payload)])
    return words + u32s([zlib.crc32(words)])


def model_seeds():
    models = WS / "models" / "default"
    if not (models / "manifest.json").exists():
        return
    m = (models / "manifest.json").read_bytes()
    a = (models / "adaptation.safetensors").read_bytes()
    w = (models / "perception.weights").read_bytes()
    put("model_folder", "manifest", b"\x00\x00" + m)
    put("model_folder", "manifest-rehash", b"\x00\x01" + m)
    put("model_folder", "manifest-tiny-base", b"\x04\x01" + m)
    v1 = json.loads(m)
    v1["format_version"] = 1
    del v1["native"]
    del v1["files"]["perception.weights"]
    put("model_folder", "manifest-v1", b"\x00\x01" + json.dumps(v1, indent=2).encode())
    put("model_folder", "adaptation", b"\x01\x00" + a)
    put("model_folder", "adaptation-rehash", b"\x01\x01" + a)
    put("model_folder", "adaptation-tiny", b"\x05\x01" + a)
    # The real weights are 2 MB: patch mode (offset, bytes) writes over them instead.
    put("model_folder", "weights-patch-header", b"\x03\x00" + struct.pack("<I", 0) + w[:44])
    put("model_folder", "weights-patch-crc", b"\x03\x03" + struct.pack("<I", 44) + w[44:300])
    put("model_folder", "weights-patch-truncate", b"\x03\x07" + struct.pack("<I", 4096) + w[4096:4160])
    t = tiny_weights()
    put("model_folder", "weights-tiny", b"\x06\x03" + t)
    put("model_folder", "weights-tiny-patch", b"\x07\x03" + struct.pack("<I", 12) + t[12:44])
    put("model_folder", "weights-default-head", b"\x02\x03" + w[:4096])
    put("native_weights", "tiny", b"\x00" + t)
    put("native_weights", "tiny-crc", b"\x02" + t)
    put("native_weights", "default-head", b"\x02" + w[:65536])
    rng = random.Random(7)
    for k in range(4):
        spec = bytes(rng.randrange(256) for _ in range(8))
        put("native_weights", f"built-{k}", b"\x01" + spec + bytes(rng.randrange(256) for _ in range(256)))
    # The tract loader: patches of the shipped graph (1.9 MB, above the seeds' 1 MiB: the target
    # patches it in place) at its first bytes and its middle.
    g = (models / "perception.onnx").read_bytes()
    put("onnx_graph", "patch-head", b"\x01" + struct.pack("<I", 0) + g[:64])
    put("onnx_graph", "patch-middle", b"\x01" + struct.pack("<I", len(g) // 2) + g[len(g) // 2:len(g) // 2 + 64])


# ---------------------------------------------------------------------------------------------
# Galleries (runtime/src/gallery_file.rs): model id `fuzz-model`, as the target loads them.

def gallery(embeddings, dim, classes, labels, model="fuzz-model", good_sum=True):
    e, c = f32s(embeddings), u32s(classes)
    meta = {"format": "metaview-gallery", "format_version": "1", "model": model,
            "labels": json.dumps(labels), "sha256": sha(e, c) if good_sum else "0" * 64}
    return safetensors([("classes", "U32", [len(classes)], c), ("embeddings", "F32", [len(classes), dim], e)], meta)


def gallery_seeds():
    dims = [0, 1, 2, 3, 4, 7, 16, 256, 512, 513]
    put("gallery", "three-4", b"\x00" + bytes([dims.index(4)])
        + gallery([1, 0, 0, 0, 0, 1, 0, 0, 0.8, 0.2, 0, 0], 4, [0, 1, 0], ["mug", "chair"]))
    put("gallery", "bad-sum", b"\x00" + bytes([dims.index(4)])
        + gallery([1, 0, 0, 0], 4, [0], ["mug"], good_sum=False))
    rng = random.Random(3)
    emb = [rng.uniform(-1, 1) for _ in range(2 * 256)]
    put("gallery", "two-256", b"\x00" + bytes([dims.index(256)]) + gallery(emb, 256, [0, 1], ["Cup", "Vase"]))
    put("gallery", "other-model", b"\x00" + bytes([dims.index(2)])
        + gallery([0.5, 0.5], 2, [0], ["x"], model="a" * 64))
    for k in range(4):
        put("gallery", f"built-{k}", b"\x01" + bytes(rng.randrange(256) for _ in range(64 + 64 * k)))


# ---------------------------------------------------------------------------------------------
# View-grid datasets (runtime/src/dataset.rs).

def dataset(version=2, visibility=False, occupied=3):
    elevations, azimuths, size = [-30.0, 30.0], 3, 4
    classes = ["cup", "lamp"]
    objects = [{"name": f"obj{o}", "class": o % 2, "source": f"src{o}"} for o in range(occupied)]
    views = bytes((i * 7 + o) % 256 for o in range(occupied) for i in range(len(elevations) * azimuths * size * size))
    labels = u32s([o["class"] for o in objects])
    tensors = [("views", "U8", [occupied, len(elevations), azimuths, size, size], views), ("labels", "U32", [occupied], labels)]
    parts = [views, labels]
    if visibility:
        vis = bytes((o * 50 + i * 40) % 256 for o in range(occupied) for i in range(len(elevations) * azimuths))
        tensors.append(("visibility", "U8", [occupied, len(elevations), azimuths], vis))
        parts.append(vis)
    meta = {"format": "metaview.view-grid-dataset", "format_version": str(version),
            "grid_elevations_deg": json.dumps(elevations), "grid_azimuths": str(azimuths),
            "image_size": str(size), "classes": json.dumps(classes), "objects": json.dumps(objects),
            "provenance": json.dumps({"command": "fuzz/seeds.py"}), "sha256": sha(*parts)}
    return safetensors(tensors, meta)


def dataset_seeds():
    put("dataset", "tiny-v2", b"\x00" + dataset())
    put("dataset", "tiny-v2-visibility", b"\x00" + dataset(visibility=True))
    put("dataset", "tiny-v1", b"\x00" + dataset(version=1))
    put("dataset", "empty", b"\x00" + dataset(occupied=0))
    rng = random.Random(5)
    for k in range(4):
        put("dataset", f"built-{k}", b"\x01" + bytes(rng.randrange(256) for _ in range(128 + 96 * k)))
    # A dataset rendered by the simulator, where a binary has been built.
    for build in ["release", "debug"]:
        sim = WS / "target" / build / "metaview-sim"
        if sim.exists():
            with tempfile.TemporaryDirectory() as tmp:
                for name, extra in [("sim", []), ("sim-occluded", ["--occluder-seed", "1"])]:
                    out = Path(tmp) / f"{name}.safetensors"
                    cmd = [str(sim), "render", "--procedural", "--instances", "1", "--grid", "2x3",
                           "--size", "8", "--supersample", "1", "--out", str(out)] + extra
                    if subprocess.run(cmd, capture_output=True).returncode == 0 and out.exists():
                        put("dataset", name, b"\x00" + out.read_bytes())
            break
    if DATA.is_dir():
        for f in sorted(DATA.rglob("*.safetensors")):
            if f.stat().st_size < 5 << 20:
                put("dataset", f.stem, b"\x00" + f.read_bytes())


# ---------------------------------------------------------------------------------------------
# Meshes (firmware-sim/src/mesh.rs): first byte 0 = OBJ, 1 = OFF, 2 = STL.

def obj_to_triangles(text):
    vs, tris = [], []
    for line in text.splitlines():
        p = line.split()
        if not p:
            continue
        if p[0] == "v":
            vs.append(tuple(float(x) for x in p[1:4]))
        elif p[0] == "f":
            idx = [int(x.split("/")[0]) for x in p[1:]]
            idx = [i - 1 if i > 0 else len(vs) + i for i in idx]
            for k in range(1, len(idx) - 1):
                tris.append((vs[idx[0]], vs[idx[k]], vs[idx[k + 1]]))
    return tris


def stl_ascii(tris):
    out = ["solid fuzz"]
    for t in tris:
        out.append("  facet normal 0 0 0\n    outer loop")
        out += [f"      vertex {x:.6g} {y:.6g} {z:.6g}" for x, y, z in t]
        out.append("    endloop\n  endfacet")
    out.append("endsolid fuzz\n")
    return "\n".join(out).encode()


def stl_binary(tris):
    out = b"fuzz seed".ljust(80, b"\0") + struct.pack("<I", len(tris))
    for t in tris:
        out += struct.pack("<3f", 0, 0, 0) + b"".join(struct.pack("<3f", *v) for v in t) + b"\0\0"
    return out


TETRA_OBJ = b"v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nf 1 3 2\nf 1 2 4\nf 2 3 4\nf 3 1 4\n"
QUAD_OBJ = b"# quad and negative indices\nv 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nvn 0 0 1\nvt 0 0\nf 1//1 2//1 3//1 4//1\nf -1 -2 -3\n"
TETRA_OFF = b"OFF\n# a tetrahedron\n4 4 6\n0 0 0\n1 0 0\n0 1 0\n0 0 1\n3 0 2 1\n3 0 1 3\n3 1 2 3\n3 2 0 3\n"
GLUED_OFF = b"OFF4 1 0\n0 0 0\n1 0 0\n1 1 0\n0 1 0\n4 0 1 2 3 255 0 0\n"


def mesh_seeds():
    put("mesh", "tetra-obj", b"\x00" + TETRA_OBJ)
    put("mesh", "quad-obj", b"\x00" + QUAD_OBJ)
    put("mesh", "tetra-off", b"\x01" + TETRA_OFF)
    put("mesh", "glued-off", b"\x01" + GLUED_OFF)
    put("mesh", "tetra-off-chunked", b"\x09" + TETRA_OFF)
    tetra = obj_to_triangles(TETRA_OBJ.decode())
    put("mesh", "tetra-stl-ascii", b"\x02" + stl_ascii(tetra))
    put("mesh", "tetra-stl-binary", b"\x02" + stl_binary(tetra))
    put("mesh", "tetra-STL-upper", b"\x06" + stl_binary(tetra))
    if not DATA.is_dir():
        return
    objs = sorted((f for f in (DATA / "infomr").rglob("*.obj") if f.stat().st_size < 200_000), key=lambda f: f.stat().st_size)
    # The two smallest, two around 30 KB, one large.
    picked = objs[:2] + [f for f in objs if f.stat().st_size > 30_000][:2] + [f for f in objs if f.stat().st_size > 150_000][:1]
    for f in picked:
        text = f.read_bytes()
        put("mesh", f"infomr-{f.parent.name}-{f.stem}", b"\x00" + text)
    if picked:
        tris = obj_to_triangles(picked[0].read_text())
        put("mesh", "infomr-stl-ascii", b"\x02" + stl_ascii(tris))
        put("mesh", "infomr-stl-binary", b"\x02" + stl_binary(tris))
    offs = sorted((f for f in (DATA / "modelnet-samples").rglob("*.off") if f.stat().st_size < 200_000), key=lambda f: f.stat().st_size)
    for f in offs[:4]:
        put("mesh", f"modelnet-{f.stem}", b"\x01" + f.read_bytes())


# ---------------------------------------------------------------------------------------------
# Frames: COIL-20 photographs (PNG, 8-bit gray) as PNG, PGM, PPM, PAM and JPEG streams.

def png_gray(data):
    """Decodes an 8-bit grayscale, non-interlaced PNG: (width, height, pixels) or None."""
    if data[:8] != b"\x89PNG\r\n\x1a\n":
        return None
    at, idat, w = 8, b"", None
    while at < len(data):
        n, kind = struct.unpack(">I4s", data[at:at + 8])
        body = data[at + 8:at + 8 + n]
        if kind == b"IHDR":
            w, h, depth, colour, _, _, interlace = struct.unpack(">IIBBBBB", body)
            if depth != 8 or colour != 0 or interlace:
                return None
        elif kind == b"IDAT":
            idat += body
        at += 12 + n
    raw, out, prev = zlib.decompress(idat), bytearray(), bytearray(w)
    for y in range(h):
        f, line = raw[y * (w + 1)], bytearray(raw[y * (w + 1) + 1:(y + 1) * (w + 1)])
        for x in range(w):
            a = line[x - 1] if x else 0
            b, c = prev[x], prev[x - 1] if x else 0
            if f == 1:
                line[x] = (line[x] + a) & 255
            elif f == 2:
                line[x] = (line[x] + b) & 255
            elif f == 3:
                line[x] = (line[x] + (a + b) // 2) & 255
            elif f == 4:
                p = a + b - c
                pa, pb, pc = abs(p - a), abs(p - b), abs(p - c)
                line[x] = (line[x] + (a if pa <= pb and pa <= pc else b if pb <= pc else c)) & 255
        out += line
        prev = line
    return w, h, bytes(out)


def jpegs(coil_pngs):
    """JPEG frames: COIL photographs through PIL where it is installed, else small JPEG files
    that exist on this machine (test images of the decoders in the cargo registry)."""
    try:
        from PIL import Image  # noqa: PLC0415
        import io  # noqa: PLC0415
        out = []
        for f in coil_pngs[:2]:
            buf = io.BytesIO()
            Image.open(f).convert("RGB").resize((160, 120)).save(buf, "JPEG", quality=80)
            out.append(buf.getvalue())
        return out
    except Exception:  # noqa: BLE001
        pass
    found = []
    registry = Path.home() / ".cargo" / "registry" / "src"
    for pattern in ["jpeg-decoder-*/benches/tower_grayscale.jpg", "image-*/tests/images/jpg/progressive/test.jpg"]:
        for f in sorted(registry.glob(f"*/{pattern}"))[:1]:
            if f.stat().st_size < 300_000:
                found.append(f.read_bytes())
    return found


def pgm(w, h, px):
    return f"P5\n# COIL-20\n{w} {h}\n255\n".encode() + px


def frame_seeds():
    coil = sorted((DATA / "coil-20").glob("obj*__0.png"))[:3] if DATA.is_dir() else []
    pngs = [f.read_bytes() for f in coil]
    grays = [g for g in (png_gray(p) for p in pngs) if g]
    frames = []
    if pngs:
        put("frames", "coil-png-pair", b"\x00\x00" + pngs[0] + pngs[1 % len(pngs)])
        put("frames", "coil-png-chunked", b"\x00\x03" + pngs[0])
        frames.append(pngs[0])
    for i, (w, h, px) in enumerate(grays[:2]):
        p5 = pgm(w, h, px)
        p6 = f"P6 {w} {h} 255\n".encode() + bytes(v for v in px for _ in range(3))
        p7 = f"P7\nWIDTH {w}\nHEIGHT {h}\nDEPTH 1\nMAXVAL 255\nTUPLTYPE GRAYSCALE\nENDHDR\n".encode() + px
        put("frames", f"coil-pgm-{i}", b"\x00\x00" + p5)
        put("frames", f"coil-pgm-ppm-pam-{i}", b"\x00\x05" + p5 + p6 + p7)
        put("frames", f"coil-pgm-size1-{i}", b"\x02\x00" + p5)
        # Mode 8: the PNM header from binary fields (kind 4 = P5), then the pixels.
        fields = bytes([4]) + struct.pack("<QQH", w, h, 255)
        put("frames", f"coil-pnm-fields-{i}", b"\x08\x00" + fields + px)
        put("frames", f"coil-pam-fields-{i}", b"\x08\x00" + bytes([6]) + struct.pack("<QQH", w, h, 255) + px)
        # Raw gray: a 32 x 32 crop of the photograph, three frames, moves after the header.
        crop = bytes(px[(48 + y) * w + 48 + x] for y in range(32) for x in range(32))
        put("frames", f"coil-raw32-{i}", b"\x01\x1f\x1f" + bytes([2, 0, 0x11, 0xF1, 0x01]) + crop * 3)
        frames.append(p5)
    js = jpegs(coil)
    for i, j in enumerate(js):
        put("frames", f"jpeg-{i}", b"\x00\x00" + j)
        put("frames", f"jpeg-chunked-{i}", b"\x00\x07" + j)
        frames.append(j)
    if pngs and js:
        put("frames", "mixed", b"\x00\x00" + js[0] + pngs[0] + (pgm(*grays[0]) if grays else b""))
    # Hand-written frames that need no data.
    tiny = pgm(4, 3, bytes(range(0, 240, 20)))
    put("frames", "tiny-pgm", b"\x00\x00" + tiny + tiny)
    put("frames", "tiny-pbm", b"\x00\x00" + b"P4\n9 2\n" + b"\xff\x80\x00\x00")
    put("frames", "tiny-raw", b"\x01\x03\x02" + b"\x00\x01\x10\x1f\x00" + bytes(range(48)))
    frames.append(tiny)

    # Rig transcripts: greeting, FRAME answers with their bytes, an ERROR.
    def transcript(fs, eol=b"\n"):
        out = b"METAVIEW-RIG 1 5x6" + eol
        for k, f in enumerate(fs):
            out += f"FRAME 2 {k % 6} {len(f)}".encode() + eol + f
        return out + b"ERROR out of film" + eol

    put("rig_protocol", "tiny", b"\x00" + transcript([tiny, tiny]))
    put("rig_protocol", "tiny-crlf-chunked", b"\x03" + transcript([tiny], b"\r\n"))
    put("rig_protocol", "greeting-only", b"\x00METAVIEW-RIG 1 5x6\n")
    put("rig_protocol", "garbage", b"\x00METAVIEW-RIG 1 5x6\nFRAME 2 0 x\n")
    if len(frames) > 1:
        put("rig_protocol", "coil", b"\x00" + transcript(frames[:3]))
        put("rig_protocol", "coil-chunked", b"\x05" + transcript(frames[1:3]))


# ---------------------------------------------------------------------------------------------
# Split files and task shapes (runtime/src/split.rs, runtime/src/episode.rs).

def split_seeds():
    split = DATA / "infomr-split.json"
    if split.exists():
        put("split_json", "infomr-split", b"\x00" + split.read_bytes())
    put("split_json", "small", b"\x00" + b'{"meta_train":["a","b"],"meta_val":["c"],"meta_test":["d"],"seed":7}\n')
    put("split_json", "overlap", b"\x00" + b'{"meta_train":["a"],"meta_val":["a"],"meta_test":["d"]}')
    rng = random.Random(11)
    for mode in ["category", "intra-instance", "inter-instance"]:
        shape = json.dumps({"mode": mode, "way": 3, "shot": 1, "query": 2}).encode()
        pool = bytes([2, 6]) + bytes([5, 4, 8, 3, 6, 7]) + bytes(rng.randrange(256) for _ in range(24))
        put("split_json", f"task-{mode}", b"\x01" + bytes([len(shape)]) + shape + pool)
    put("split_json", "task-default", b"\x01\x02{}" + bytes(rng.randrange(256) for _ in range(40)))
    for k in range(3):
        put("split_json", f"seeded-{k}", b"\x02" + bytes(rng.randrange(256) for _ in range(96)))


def main():
    (FUZZ / "corpus").mkdir(exist_ok=True)
    if not DATA.is_dir():
        print(f"no data at {DATA}: seeds from the repository and hand-written ones only", file=sys.stderr)
    model_seeds()
    gallery_seeds()
    dataset_seeds()
    mesh_seeds()
    frame_seeds()
    split_seeds()
    for t in sorted(COUNTS):
        print(f"  {t}: {COUNTS[t]} seeds")


if __name__ == "__main__":
    main()
