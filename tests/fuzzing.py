"""A seeded mutator over every input kind hippoloc reads, and a judge of what the command made of
each mutated input (issue 12). Used by tests/test_fuzz.py (a fast seeded subset) and
studies/fuzz.py (the long run).

One case = one input kind, one seed: a private copy of a small base input (a 5 s cut of the
bundled EM dataset, a 2.5 s cut of the bundled acoustic one, an RSS-CSV dataset, the example
mission, grid, scenario, vehicle, path and a trajectory CSV), one mutation of one file (or one
bad number on the command line), and the command that reads it, run in-process with a
timeout. The judge (``run_case``) accepts exactly two outcomes:

error
    exit 2 and one stderr line "hippoloc: error: ..." (warning lines before it allowed),
    nothing written where an output was asked for, and the inputs byte-identical;
ok
    exit 0 with outputs that are complete and finite (no NaN/inf in CSV or JSON outputs or in
    stdout's figures, at least one data row), and the inputs byte-identical.
Everything else is a finding: a traceback, a hang, another exit code, a silent wrong result,
or inputs touched.

The mutations are generic (values replaced by NaN, inf, 0, -1, 1e300, huge integers, wrong
types, empty or absurd strings, keys and tables deleted or added, files truncated, bytes
flipped, nesting, non-UTF-8), not derived from what the code checks, so they find what the
validation forgot.
"""

from __future__ import annotations

import contextlib
import csv
import hashlib
import io
import json
import math
import os
import re
import shutil
import signal
import sys
import threading
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
BUNDLED_EM = REPO / "datasets" / "em-rectangle-inside"
BUNDLED_AC = REPO / "datasets" / "acoustic-reverb-water"
EXAMPLES = REPO / "hippoloc" / "examples"

KINDS = ("tank", "manifest", "calibration", "truth", "depth", "rss_csv", "sigmf_meta", "iq_data",
         "cu8", "wav", "mission", "grid", "scenario", "vehicle", "path", "trajectory", "cli")

NUMBERS = [math.nan, math.inf, -math.inf, 0, 0.0, -1, -1.5, 1e300, -1e300, 1e-300, 2 ** 62,
           -(2 ** 62), 1e9, 1e-9, 7, 5e-324, 1e-320, -0.0, 1.7976931348623157e308]
STRINGS = ["", " ", "nonexistent.file", ".", "..", "/", "x" * 5000, "\u00e9\u00e8\u4e2d", "a\tb",
           "-1", "nan", "A9", "../../../etc/passwd"]
CELLS = ["nan", "inf", "-inf", "", "abc", "1e300", "-1", "0", "1e-300", "-1e300", "0x10", "1,5"]


# -- the base inputs ----------------------------------------------------------------------------
def _cut_em(src: Path, dst: Path, bursts: int = 25) -> None:
    """The bundled EM dataset's first ``bursts`` captures (5 s)."""
    dst.mkdir(parents=True)
    for name in ("dataset.toml", "tank.toml", "true-model.toml"):
        shutil.copy(src / name, dst / name)
    meta = json.loads((src / "em.sigmf-meta").read_text())
    meta["global"].pop("core:sha512", None)
    meta["captures"] = meta["captures"][:bursts]
    (dst / "em.sigmf-meta").write_text(json.dumps(meta, indent=1))
    per = meta["captures"][1]["core:sample_start"]
    with open(src / "em.sigmf-data", "rb") as f:
        (dst / "em.sigmf-data").write_bytes(f.read(bursts * per * 2))
    for name, limit in (("truth.csv", bursts / 5.0), ("depth.csv", bursts / 5.0)):
        lines = (src / name).read_text().splitlines()
        keep = [lines[0]] + [ln for ln in lines[1:] if float(ln.split(",")[0]) <= limit + 0.3]
        (dst / name).write_text("\n".join(keep) + "\n")


def _cut_acoustic(src: Path, dst: Path, seconds: float = 2.5) -> None:
    import soundfile as sf

    dst.mkdir(parents=True)
    for name in ("dataset.toml", "tank.toml"):
        shutil.copy(src / name, dst / name)
    data, fs = sf.read(src / "audio.wav", dtype="int16", frames=int(seconds * 117000))
    sf.write(dst / "audio.wav", data, fs, subtype="PCM_16")
    for name in ("truth.csv", "depth.csv"):
        lines = (src / name).read_text().splitlines()
        keep = [lines[0]] + [ln for ln in lines[1:] if float(ln.split(",")[0]) <= seconds + 0.3]
        (dst / name).write_text("\n".join(keep) + "\n")


def _rss_dataset(em: Path, dst: Path) -> None:
    """RSS readings (the bundled true model along the EM cut's truth), as a sweep records them."""
    from hippoloc.calibration.file import load_calibration
    from hippoloc.config import load_tank_config
    from hippoloc.em.model import RssModel

    dst.mkdir(parents=True)
    for name in ("tank.toml", "true-model.toml", "truth.csv", "depth.csv"):
        shutil.copy(em / name, dst / name)
    tank = load_tank_config(em / "tank.toml")
    model = RssModel.from_config(tank.em, tank.water, load_calibration(em / "true-model.toml"),
                                 dims=2, plane_z_m=0.4)
    ids = [b.id for b in tank.em.beacons]
    truth = np.loadtxt(em / "truth.csv", delimiter=",", skiprows=1)
    rng = np.random.default_rng(0)
    rows = []
    for t in np.arange(0.0, truth[-1, 0], 0.2):
        p = [np.interp(t, truth[:, 0], truth[:, 1]), np.interp(t, truth[:, 0], truth[:, 2])]
        z = model.h(np.array(p)) + rng.normal(0, 1.0, len(ids))
        rows.append([f"{t:.3f}"] + [f"{v:.3f}" for v in z] + ["30.0"] * len(ids))
    with open(dst / "rss.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["t_s"] + [f"rss_{i}_db" for i in ids] + [f"snr_{i}_db" for i in ids])
        w.writerows(rows)
    text = (em / "dataset.toml").read_text()
    text = re.sub(r"\[iq\][^\[]*", '[rss]\npath = "rss.csv"\n\n', text)
    (dst / "dataset.toml").write_text(text)


def _cu8_dataset(em: Path, dst: Path) -> None:
    """The EM cut's samples as one raw cu8 file described in the manifest."""
    dst.mkdir(parents=True)
    for name in ("tank.toml", "true-model.toml", "truth.csv", "depth.csv"):
        shutil.copy(em / name, dst / name)
    shutil.copy(em / "em.sigmf-data", dst / "em.cu8")
    text = (em / "dataset.toml").read_text()
    text = re.sub(r"\[iq\][^\[]*", '[iq]\npath = "em.cu8"\nformat = "cu8"\nsample_rate_hz = 2048000.0\n'
                  'center_frequency_hz = 433750000.0\n\n', text)
    (dst / "dataset.toml").write_text(text)


GRID = """format_version = 1
tank = "tank.toml"
dwell_s = 0.05
settle_s = 0.0

[grid]
x_m = [1.0, 2.0]
y_m = [1.0, 1.5]
step_m = 0.5
"""

TRAJECTORY = "t,x,y,z\n" + "".join(f"{2 * k},{1.0 + 0.1 * k},{1.0 + 0.05 * k},0.5\n" for k in range(8))


def make_base(root: Path) -> Path:
    """Every base input under ``root/base`` (made once per session; ~2 s)."""
    base = Path(root) / "base"
    if (base / "done").exists():
        return base
    shutil.rmtree(base, ignore_errors=True)
    _cut_em(BUNDLED_EM, base / "em")
    _cut_acoustic(BUNDLED_AC, base / "ac")
    _rss_dataset(base / "em", base / "rss")
    _cu8_dataset(base / "em", base / "cu8")
    files = base / "files"
    files.mkdir()
    shutil.copy(EXAMPLES / "tank.toml", files / "tank.toml")
    shutil.copy(EXAMPLES / "tank.toml", base / "tank.toml")        # the path file's "../tank.toml"
    shutil.copy(EXAMPLES / "mission.toml", files / "mission.toml")
    (files / "grid.toml").write_text(GRID)
    shutil.copy(EXAMPLES / "scenarios" / "thesis-table-4.1.toml", files / "scenario.toml")
    shutil.copy(EXAMPLES / "vehicle.toml", files / "vehicle.toml")
    shutil.copy(EXAMPLES / "paths" / "tank-loop.toml", files / "path.toml")
    (files / "trajectory.csv").write_text(TRAJECTORY)
    (base / "done").write_text("")
    return base


# -- mutations ----------------------------------------------------------------------------------
def _leaves(obj, path=()):
    """Paths to every value of a parsed TOML/JSON document (tables and lists included)."""
    out = [path] if path else []
    if isinstance(obj, dict):
        for k, v in obj.items():
            out += _leaves(v, path + (k,))
    elif isinstance(obj, list):
        for i, v in enumerate(obj[:8]):
            out += _leaves(v, path + (i,))
    return out


def _get_parent(doc, path):
    node = doc
    for p in path[:-1]:
        node = node[p]
    return node


def _replacement(rng, old):
    pools = [NUMBERS, STRINGS, [True, False, [], [math.nan], [1e300, -1e300], {}, {"x": 1},
                                [[1, 2], [3]], list(range(50))]]
    if isinstance(old, (int, float)) and not isinstance(old, bool) and rng.random() < 0.7:
        return NUMBERS[rng.integers(len(NUMBERS))]
    if isinstance(old, str) and rng.random() < 0.6:
        return STRINGS[rng.integers(len(STRINGS))]
    pool = pools[rng.integers(len(pools))]
    return pool[rng.integers(len(pool))]


def mutate_document(doc, rng) -> str:
    """One structural mutation of a parsed document, in place; returns what it did."""
    leaves = _leaves(doc)
    if not leaves:
        doc["unexpected"] = 1
        return "added a key to an empty document"
    path = leaves[rng.integers(len(leaves))]
    parent = _get_parent(doc, path)
    key = path[-1]
    op = rng.choice(["replace", "replace", "replace", "delete", "add", "scale"])
    name = ".".join(str(p) for p in path)
    if op == "delete":
        del parent[key]
        return f"deleted {name}"
    if op == "add" and isinstance(parent, dict):
        parent["unexpected_key"] = _replacement(rng, None)
        return f"added unexpected_key beside {name}"
    if op == "scale" and isinstance(parent[key], (int, float)) and not isinstance(parent[key], bool):
        factor = [1e6, 1e-6, -1.0, 1000.0, 0.001][rng.integers(5)]
        new = parent[key] * factor
        parent[key] = int(new) if isinstance(parent[key], int) and abs(new) < 2 ** 62 else float(new)
        return f"{name} scaled by {factor:g}"
    new = _replacement(rng, parent[key])
    parent[key] = new
    return f"{name} = {new!r}"[:120]


def _text_mutation(data: bytes, rng) -> tuple[bytes, str]:
    op = rng.choice(["truncate", "garbage", "empty", "nul", "nonutf8", "nest", "duplicate"])
    if op == "truncate":
        k = int(rng.integers(0, max(len(data), 1)))
        return data[:k], f"truncated at byte {k}"
    if op == "garbage":
        k = int(rng.integers(0, max(len(data), 1)))
        return data[:k] + bytes(rng.integers(0, 256, 64, dtype=np.uint8)) + data[k:], f"64 random bytes at {k}"
    if op == "empty":
        return b"", "emptied"
    if op == "nul":
        return data.replace(b"=", b"=\x00", 1), "a NUL byte after the first ="
    if op == "nonutf8":
        return b"\xff\xfe\xc3\x28" + data, "non-UTF-8 bytes first"
    if op == "nest":
        return data + b"\nnested = " + b"[" * 20000 + b"]" * 20000 + b"\n", "20,000 nested arrays"
    return data + b"\n" + data, "the whole text twice (duplicate keys and tables)"


def _mutate_document_file(path: Path, rng, loads, dumps) -> str:
    """A quarter of the time a text mutation, else one structural mutation of the parsed file."""
    if rng.random() < 0.25:
        data, what = _text_mutation(path.read_bytes(), rng)
        path.write_bytes(data)
        return what
    doc = loads(path.read_text())
    what = mutate_document(doc, rng)
    try:
        path.write_text(dumps(doc))
    except (TypeError, ValueError):      # a value the format cannot hold: write it as text instead
        path.write_text(path.read_text() + "\nbroken = [\n")
        what += " (not representable: unterminated array appended)"
    return what


def mutate_toml(path: Path, rng) -> str:
    import tomli_w

    try:
        import tomllib
    except ModuleNotFoundError:          # Python 3.10
        import tomli as tomllib
    return _mutate_document_file(path, rng, tomllib.loads, tomli_w.dumps)


def mutate_json(path: Path, rng) -> str:
    return _mutate_document_file(path, rng, json.loads, json.dumps)


def mutate_csv(path: Path, rng) -> str:
    text = path.read_text()
    rows = list(csv.reader(io.StringIO(text)))
    op = rng.choice(["cell", "cell", "column", "header", "swap", "repeat", "cut", "header_only",
                     "bytes", "huge", "reverse", "extra", "constant_time"])
    body = rows[1:]
    if op == "cell" and body:
        i = int(rng.integers(len(body)))
        j = int(rng.integers(len(body[i])))
        body[i][j] = CELLS[rng.integers(len(CELLS))]
        what = f"row {i + 1} column {rows[0][j]} = {body[i][j]!r}"
    elif op == "column" and len(rows[0]) > 1:
        j = int(rng.integers(len(rows[0])))
        what = f"column {rows[0][j]} deleted"
        rows = [r[:j] + r[j + 1:] for r in rows]
        body = rows[1:]
    elif op == "header":
        j = int(rng.integers(len(rows[0])))
        what = f"header {rows[0][j]} renamed"
        rows[0][j] = "zz\u00e9"
    elif op == "swap" and len(body) > 3:
        i = int(rng.integers(len(body) - 1))
        body[i], body[i + 1] = body[i + 1], body[i]
        what = f"rows {i + 1} and {i + 2} swapped (time out of order)"
    elif op == "repeat" and body:
        i = int(rng.integers(len(body)))
        body.insert(i, list(body[i]))
        what = f"row {i + 1} repeated"
    elif op == "cut":
        k = int(rng.integers(len(text)))
        path.write_text(text[:k])
        return f"cut at character {k}"
    elif op == "header_only":
        body = []
        what = "header only"
    elif op == "bytes":
        data = text.encode()
        path.write_bytes(data[:20] + b"\xff\xfe\x80" + data[20:])
        return "non-UTF-8 bytes in the first line"
    elif op == "huge" and body:
        body[0][-1] = "9" * 200000
        what = "a 200,000-digit field"
    elif op == "reverse" and body:
        body = body[::-1]
        what = "rows reversed"
    elif op == "extra":
        rows[0].append("extra")
        body = [r + ["1"] for r in body]
        what = "an extra column"
    elif op == "constant_time" and body:
        for r in body:
            r[0] = body[0][0]
        what = "every time the same"
    else:
        body = []
        what = "header only"
    out = io.StringIO()
    csv.writer(out, lineterminator="\n").writerows([rows[0]] + body)
    path.write_text(out.getvalue())
    return what


def mutate_wav(path: Path, rng) -> str:
    import soundfile as sf

    data = bytearray(path.read_bytes())
    op = rng.choice(["truncate", "rate", "channels", "bits", "zeros", "clipped", "nan_float",
                     "stereo", "garbage", "datasize"])
    if op == "truncate":
        k = int([0, 10, 44, 100, len(data) // 2, len(data) - 1][rng.integers(6)])
        path.write_bytes(bytes(data[:k]))
        return f"truncated to {k} bytes"
    if op == "rate":
        v = int([0, 1, 8000, 0xFFFFFFFF, 117001][rng.integers(5)])
        data[24:28] = v.to_bytes(4, "little")
        path.write_bytes(bytes(data))
        return f"header sample rate {v}"
    if op == "channels":
        v = int([0, 7][rng.integers(2)])
        data[22:24] = v.to_bytes(2, "little")
        path.write_bytes(bytes(data))
        return f"header channels {v}"
    if op == "bits":
        v = int([0, 7, 64][rng.integers(3)])
        data[34:36] = v.to_bytes(2, "little")
        path.write_bytes(bytes(data))
        return f"header bits per sample {v}"
    if op == "datasize":
        v = int([0, 0xFFFFFFFF, 12][rng.integers(3)])
        data[40:44] = v.to_bytes(4, "little")
        path.write_bytes(bytes(data))
        return f"header data size {v}"
    if op == "garbage":
        k = int(rng.integers(44, len(data)))
        data[k:k + 4096] = bytes(rng.integers(0, 256, min(4096, len(data) - k), dtype=np.uint8))
        path.write_bytes(bytes(data))
        return f"4 kB of random bytes at {k}"
    audio, fs = sf.read(path, dtype="float32")
    if op == "zeros":
        sf.write(path, np.zeros_like(audio), fs, subtype="PCM_16")
        return "silence"
    if op == "clipped":
        sf.write(path, np.clip(audio * 1000, -1, 1), fs, subtype="PCM_16")
        return "every sample clipped"
    if op == "nan_float":
        audio = audio.copy()
        audio[:: 97] = np.nan
        sf.write(path, audio, fs, subtype="FLOAT")
        return "float samples with NaNs"
    sf.write(path, np.stack([np.zeros_like(audio), audio], axis=-1), fs, subtype="PCM_16")
    return "stereo, the configured channel silent"


def mutate_iq(path: Path, rng) -> str:
    data = path.read_bytes()
    op = rng.choice(["odd", "empty", "short", "clipped", "dc", "random"])
    if op == "odd":
        path.write_bytes(data[:-1])
        return "an odd number of bytes"
    if op == "empty":
        path.write_bytes(b"")
        return "no samples"
    if op == "short":
        path.write_bytes(data[:1000])
        return "1000 bytes"
    if op == "clipped":
        path.write_bytes(bytes([255, 0]) * (len(data) // 2))
        return "every sample at full scale"
    if op == "dc":
        path.write_bytes(bytes([127]) * len(data))
        return "a constant (no signal)"
    path.write_bytes(bytes(rng.integers(0, 256, len(data), dtype=np.uint8)))
    return "random bytes"


# -- the cases ----------------------------------------------------------------------------------
@dataclass
class Case:
    kind: str
    seed: int
    mutation: str
    argv: list
    outputs: list = field(default_factory=list)     # files the command was asked to write
    inputs: Path | None = None                        # everything under it must stay as it was
    held: object = None                               # what the case keeps open while it runs (a socket)


# every numeric option of the commands that take files, with a base command to hang it on;
# '{em}' etc. are filled with the case's copies
CLI_NUMBERS = [
    (["replay", "{em}"], ["--process-noise", "--particles", "--seed"]),
    (["replay", "{ac}"], ["--process-noise"]),
    (["crlb", "{tank}"], ["--resolution", "--depth", "--tdoa-sigma-us"]),
    (["spectrum", "{em}", "--plot", "{out}/w.png"], ["--fft-size"]),
    (["burst"], ["--fs", "--duration", "--seed", "--sound-speed"]),
    (["track", "circle", "--revolutions", "0.05"], ["--radius", "--seed"]),
    (["track", "circle"], ["--revolutions"]),
    (["explore", "run", "{scenario}"], ["--seed", "--duration"]),
    (["simulate", "em", "{out}/sim"], ["--rate-hz", "--burst-samples", "--ppm", "--noise-dbfs",
                                        "--wall-bias-db", "--reflection-fraction", "--seed"]),
    (["simulate", "acoustic", "{out}/sima", "--duration", "1"], ["--fs", "--snr-db", "--drift-ppm", "--seed"]),
    (["simulate", "acoustic", "{out}/sima"], ["--duration"]),
    (["localize", "--source", "{em}", "--out", "{out}/l.csv"], ["--speed", "--process-noise", "--lost-after",
                                                                "--max-sigma", "--wait", "--web"]),
    (["doctor", "--tank", "{tank}", "--record", "{out}"], ["--wait", "--cpu-seconds"]),
    # the waits and counts that became loops without end (issue 21): over a link nobody answers
    (["follow", "{path}", "--mavlink", "udpout:127.0.0.1:9", "--allow-unsigned"], ["--wait"]),
    (["track", "circle", "--mavlink", "udpout:127.0.0.1:9", "--allow-unsigned"], ["--wait"]),
    (["localize", "--live", "--tank", "{tank}", "--fake-sdr", "{em}", "--duration", "1", "--out", "{out}/lv.csv"],
     ["--depth"]),
    (["explore", "campaign", "{scenario}", "--out", "{out}/camp", "--serial", "--controllers", "random"], ["--runs"]),
]
# the float extremes (issue 21: `burst --duration 1e-320` was a traceback): subnormals, the
# smallest and largest doubles, a negative zero
CLI_EXTREMES = ["1e-320", "5e-324", "-0.0", "1.7976931348623157e308", "2.2250738585072014e-308", "-1e-320"]
CLI_VALUES = ["nan", "inf", "-inf", "0", "-1", "1e300", "-1e300", "1e-300", "abc", "", "1e11",
              "99999999999999999999", "0x10"] + CLI_EXTREMES


def extreme_cases() -> list:
    """Every numeric option of CLI_NUMBERS with each float extreme: (command, flag, value)."""
    return [(command, flag, v) for command, flags in CLI_NUMBERS for flag in flags for v in CLI_EXTREMES]


def _cli_argv(command, flag: str, value: str, inp: Path, out: Path) -> list:
    """One of CLI_NUMBERS' commands on the case's copies, with ``flag`` set to ``value``."""
    fill = {"em": str(inp / "em"), "ac": str(inp / "ac"), "tank": str(inp / "files" / "tank.toml"), "out": str(out),
            "scenario": str(inp / "files" / "scenario.toml"), "path": str(inp / "files" / "path.toml")}
    return [a.format(**fill) for a in command] + [f"{flag}={value}"]


def make_cli_case(base: Path, case_dir: Path, command, flag: str, value: str) -> Case:
    """One of CLI_NUMBERS' commands with ``flag=value`` (the extremes, a mutation test's value)."""
    case = make_case(base, case_dir, "cli", 0, mutate=False)
    out = Path(case_dir) / "out"
    case.argv = _cli_argv(command, flag, value, Path(case.inputs), out)
    case.outputs = [Path(a) for a in case.argv if a.startswith(str(out))]
    case.mutation = f"{flag}={value}"
    return case


def make_case(base: Path, case_dir: Path, kind: str, seed: int, mutate: bool = True) -> Case:
    """A private copy of the base input ``kind`` reads, one mutation (none with ``mutate``
    False: the base case, which must succeed), and the command."""
    rng = np.random.default_rng([seed, KINDS.index(kind)])
    case_dir = Path(case_dir)
    shutil.rmtree(case_dir, ignore_errors=True)
    inp, out = case_dir / "in", case_dir / "out"
    out.mkdir(parents=True)
    shutil.copytree(base, inp, ignore=shutil.ignore_patterns("done"))
    if not mutate:                       # the base case: every mutator leaves its file alone
        toml = json_ = csv_ = wav = iq = lambda path, rng: "none"
    else:
        toml, json_, csv_, wav, iq = mutate_toml, mutate_json, mutate_csv, mutate_wav, mutate_iq
    em, ac, rss, cu8, files = inp / "em", inp / "ac", inp / "rss", inp / "cu8", inp / "files"
    summary = out / "summary.json"
    replay_em = ["replay", str(em), "--summary-json", str(summary), "--out", str(out / "est.csv")]

    def replay(ds):
        return ["replay", str(ds), "--summary-json", str(summary), "--out", str(out / "est.csv")]

    if kind == "tank":
        what = toml(em / "tank.toml", rng)
        shutil.copy(em / "tank.toml", files / "tank.toml")
        argv = [replay_em, ["check", str(files / "tank.toml")],
                ["crlb", str(files / "tank.toml"), "--resolution", "0.2"]][seed % 3]
    elif kind == "manifest":
        ds = [em, ac, rss, cu8][seed % 4]
        what = f"{ds.name}: " + toml(ds / "dataset.toml", rng)
        argv = replay(ds)
    elif kind == "calibration":
        what = toml(em / "true-model.toml", rng)
        argv = replay_em
    elif kind in ("truth", "depth"):
        what = csv_(em / f"{kind}.csv", rng)
        argv = replay_em
    elif kind == "rss_csv":
        what = csv_(rss / "rss.csv", rng)
        argv = replay(rss)
    elif kind == "sigmf_meta":
        what = json_(em / "em.sigmf-meta", rng)
        argv = [replay_em, ["rss", str(em), "--out", str(out / "rss.csv")],
                ["spectrum", str(em), "--plot", str(out / "w.png")]][seed % 3]
    elif kind == "iq_data":
        what = iq(em / "em.sigmf-data", rng)
        argv = [replay_em, ["rss", str(em), "--out", str(out / "rss.csv")]][seed % 2]
    elif kind == "cu8":
        what = iq(cu8 / "em.cu8", rng)
        argv = replay(cu8)
    elif kind == "wav":
        what = wav(ac / "audio.wav", rng)
        argv = replay(ac)
    elif kind == "mission":
        what = toml(files / "mission.toml", rng)
        argv = ["command", str(files / "mission.toml"), "--dry-run"]
    elif kind == "grid":
        what = toml(files / "grid.toml", rng)
        argv = ["calibrate", "--sweep", str(files / "grid.toml"), "--gantry", "sim", "--simulate-rf",
                "--out", str(out / "sweep")]
    elif kind == "scenario":
        what = toml(files / "scenario.toml", rng)
        argv = ["explore", "run", str(files / "scenario.toml"), "--summary-json", str(summary)]
    elif kind == "vehicle":
        what = toml(files / "vehicle.toml", rng)
        argv = ["track", "circle", "--revolutions", "0.05", "--vehicle", str(files / "vehicle.toml"),
                "--summary-json", str(summary)]
    elif kind == "path":
        what = toml(files / "path.toml", rng)
        argv = ["follow", str(files / "path.toml"), "--controller", "alos", "--summary-json", str(summary)]
    elif kind == "trajectory":
        what = csv_(files / "trajectory.csv", rng)
        argv = ["track", str(files / "trajectory.csv"), "--summary-json", str(summary)]
    elif kind == "cli":
        command, flags = CLI_NUMBERS[rng.integers(len(CLI_NUMBERS))]
        flag = flags[rng.integers(len(flags))]
        value = CLI_VALUES[rng.integers(len(CLI_VALUES))]
        argv = _cli_argv(command, flag, value, inp, out)
        what = f"{flag}={value}"
    else:
        raise ValueError(kind)
    outputs = [Path(a) for a in argv if str(a).startswith(str(out))]
    return Case(kind, seed, what, [str(a) for a in argv], outputs, inp)


# -- the judge ----------------------------------------------------------------------------------
class _Hang(BaseException):
    pass


def _digest(root: Path) -> dict:
    out = {}
    for p in sorted(Path(root).rglob("*")):
        if p.is_file():
            out[str(p.relative_to(root))] = hashlib.sha256(p.read_bytes()).hexdigest()
    return out


_NONFINITE = re.compile(r"(?<![\w.])[-+]?(nan|inf|infinity)(?![\w])", re.IGNORECASE)


def _finite_json(obj) -> bool:
    if isinstance(obj, float):
        return math.isfinite(obj)
    if isinstance(obj, dict):
        return all(_finite_json(v) for v in obj.values())
    if isinstance(obj, list):
        return all(_finite_json(v) for v in obj)
    return True


def _output_problem(path: Path) -> str | None:
    if path.is_dir():
        return None if any(path.iterdir()) else f"{path.name}: an empty directory"
    if not path.exists():
        return f"{path.name}: not written"
    if path.suffix == ".json":
        try:
            doc = json.loads(path.read_text())
        except ValueError as exc:
            return f"{path.name}: not JSON ({exc})"
        return None if _finite_json(doc) else f"{path.name}: NaN or infinite values"
    if path.suffix == ".csv":
        text = path.read_text()
        lines = [ln for ln in text.splitlines() if ln.strip()]
        if len(lines) < 2:
            return f"{path.name}: no data rows"
        if _NONFINITE.search("\n".join(lines[1:])):
            return f"{path.name}: NaN or infinite values"
        return None
    return None if path.stat().st_size > 0 else f"{path.name}: empty"


@dataclass
class Outcome:
    case: Case
    result: str          # "error", "ok" or a finding: "traceback", "hang", "exit N", "silent", "touched"
    detail: str
    seconds: float
    stderr: str = ""

    @property
    def finding(self) -> bool:
        return self.result not in ("error", "ok")


@contextlib.contextmanager
def _warnings_to_stderr():
    """Every warning printed to stderr, as a command's process prints it, and each time (not
    once per place in the code, which hid all but the first case's numpy warnings from the
    judge); pytest's own capture of warnings set aside."""
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("always")
        warnings.showwarning = lambda message, category, filename, lineno, file=None, line=None: \
            sys.stderr.write(warnings.formatwarning(message, category, filename, lineno, line))
        yield


def run_case(case: Case, timeout_s: float = 60.0) -> Outcome:
    """Run the case's command in this process (its main thread, for the alarm) and judge it."""
    from hippoloc.cli import main

    before = _digest(case.inputs)
    out_before = {p: p.exists() for p in case.outputs}
    stdout, stderr = io.StringIO(), io.StringIO()
    use_alarm = threading.current_thread() is threading.main_thread() and hasattr(signal, "setitimer")

    def on_alarm(signum, frame):
        raise _Hang()

    old = signal.signal(signal.SIGALRM, on_alarm) if use_alarm else None
    t0 = time.perf_counter()
    rc, tb = None, None
    try:
        if use_alarm:
            signal.setitimer(signal.ITIMER_REAL, timeout_s)
        with contextlib.redirect_stdout(stdout), contextlib.redirect_stderr(stderr), _warnings_to_stderr():
            try:
                rc = main(case.argv)
            except SystemExit as exc:      # argparse
                rc = exc.code if isinstance(exc.code, int) else 1
    except _Hang:
        return Outcome(case, "hang", f"still running after {timeout_s:g} s", time.perf_counter() - t0)
    except BaseException:                  # noqa: BLE001 - every escape is a finding
        tb = traceback.format_exc(limit=-4)
    finally:
        if use_alarm:
            signal.setitimer(signal.ITIMER_REAL, 0)
            signal.signal(signal.SIGALRM, old)
    seconds = time.perf_counter() - t0
    if tb is not None:
        return Outcome(case, "traceback", tb.strip().splitlines()[-1] + "\n" + tb, seconds)
    touched = _digest(case.inputs) != before
    err_lines = [ln for ln in stderr.getvalue().splitlines() if ln.strip()]
    if rc == 2:
        errors = [ln for ln in err_lines if not ln.startswith("hippoloc: warning")]
        if len(errors) != 1 or not errors[0].startswith("hippoloc: error: "):
            return Outcome(case, "not one line", "\n".join(err_lines[-6:]), seconds)
        written = [p.name for p in case.outputs if p.exists() and not out_before[p]]
        if written:
            return Outcome(case, "touched", f"error, but wrote {', '.join(written)}", seconds)
        if touched:
            return Outcome(case, "touched", "an input changed", seconds)
        return Outcome(case, "error", errors[0], seconds)
    if rc != 0:
        return Outcome(case, f"exit {rc}", "\n".join(err_lines[-4:]), seconds)
    if touched:
        return Outcome(case, "touched", "an input changed", seconds)
    problems = [p for p in (_output_problem(o) for o in case.outputs) if p]
    if _NONFINITE.search(stdout.getvalue()):
        problems.append("NaN or inf in what it printed: " + _NONFINITE.search(stdout.getvalue()).group(0))
    if problems:
        return Outcome(case, "silent", "; ".join(problems), seconds)
    return Outcome(case, "ok", err_lines[-1] if err_lines else "", seconds, stderr.getvalue())


def environment() -> None:
    """What the cases need from the process: no display (progress bars stay off, since the
    captured streams are not terminals)."""
    os.environ.setdefault("MPLBACKEND", "Agg")


# -- edge cases made from the plausibility table (issue 21) -------------------------------------
# Generic mutations reach a well-typed absurd value only by chance; these are made from
# hippoloc/plausible.py's table itself: each field it names, set just outside each edge of its
# range (must be one error line naming the field: anything else, an exit 0 above all, is a
# finding "absurd input accepted") and on the edge itself (must not be refused for that field).
EDGE_FILES = {"tank": ("files", "tank.toml", 1), "calibration": ("em", "true-model.toml", 0),
              "vehicle": ("files", "vehicle.toml", 0), "path": ("files", "path.toml", 0),
              "scenario": ("files", "scenario.toml", 0)}


@dataclass
class EdgeCase:
    table_kind: str
    kind: str
    key: str
    value: float
    inside: bool
    extra: dict = field(default_factory=dict)


def edge_cases(inside: bool = True) -> list:
    from hippoloc.plausible import TABLE

    out = []
    for name, r in sorted(TABLE.items()):
        for f in r.fields:
            kind, key, extra = f[0], f[1], (f[2] if len(f) > 2 else {})
            step = lambda v: max(abs(v) * 1e-3, 1e-9)  # noqa: E731
            values = [(r.hi + step(r.hi), False)]
            values.append((r.lo if r.lo_open else r.lo - step(r.lo), False))
            if inside:
                values.append((r.hi, True))
                if not r.lo_open:
                    values.append((r.lo, True))
            out += [EdgeCase(name, kind, key, v, ok, extra) for v, ok in values]
    return out


def _set_key(doc, key: str, value) -> None:
    parts = [int(k) if k.isdigit() else k for k in key.split(".")]
    node = doc
    for k in parts[:-1]:
        node = node[k]
    node[parts[-1]] = value


def make_edge_case(base: Path, case_dir: Path, edge: EdgeCase) -> Case:
    import tomli_w

    from hippoloc.tomlcheck import tomllib          # tomli on Python 3.10

    where, name, seed = EDGE_FILES[edge.kind]
    case = make_case(base, case_dir, edge.kind, seed, mutate=False)
    path = Path(case.inputs) / where / name
    doc = tomllib.loads(path.read_text())
    _set_key(doc, edge.key, edge.value)
    for k, v in edge.extra.items():
        _set_key(doc, k, v)
    path.write_text(tomli_w.dumps(doc))
    case.mutation = f"{edge.key} = {edge.value!r} ({edge.table_kind} {'edge' if edge.inside else 'outside'})"
    return case


def judge_edge(edge: EdgeCase, out: Outcome) -> str | None:
    """None when the edge case went as the table says; else the finding."""
    field_name = [k for k in edge.key.split(".") if not k.isdigit()][-1]     # an array's index is not its name
    named = out.result == "error" and field_name in out.detail
    if edge.inside:
        return f"refused on its edge: {out.detail[:300]}" if named else None
    if named:
        return None
    if out.result == "ok":
        return "absurd input accepted (exit 0)"
    return f"{out.result}, not one error naming {field_name}: {out.detail[:300]}"


# -- outputs aliased to the run's inputs and to special files (issue 21) ------------------------
# Each case is a base command that succeeds (make_case, unmutated) with one of its outputs
# replaced by something it must not replace: an input named on its command line (the file, a
# symbolic link to it, a hard link to it, or a file of a dataset named there), another output
# of the run, a read-only file, a socket, a character device or a FIFO. The inputs are found
# from the command line and the files under it, not from hippoloc's table of which options are
# inputs, so a misclassified option is found too.
ALIAS_BASES = [("tank", 0), ("calibration", 0), ("sigmf_meta", 1), ("sigmf_meta", 2), ("wav", 0),
               ("rss_csv", 0), ("scenario", 0), ("vehicle", 0), ("path", 0), ("trajectory", 0), ("localize", 0)]
ALIAS_TARGETS = ("input", "symlink", "hardlink", "dataset_file", "other_output", "readonly", "socket",
                 "device", "fifo")


@dataclass
class AliasCase:
    case: Case
    target: str                  # one of ALIAS_TARGETS
    path: Path                   # what the output was pointed at
    victim: Path | None = None   # the input it aliases, if any
    before: bytes | None = None  # the read-only file's bytes


def _inputs_named(argv, root: Path) -> tuple[list, list]:
    """(files named on the command line, files inside directories named there), under root."""
    files, inside = [], []
    for a in argv:
        p = Path(a)
        if not str(p).startswith(str(root)):
            continue
        if p.is_file():
            files.append(p)
        elif p.is_dir():
            inside += sorted(q for q in p.rglob("*") if q.is_file())
    return files, inside


def make_alias_case(base: Path, case_dir: Path, seed: int) -> AliasCase | None:
    """The alias case of ``seed`` (a base command and a target, both by seed); None where the
    base has nothing to alias that way (no second output, no file input named)."""
    import socket
    import stat

    rng = np.random.default_rng([seed, 1021])
    kind, kseed = ALIAS_BASES[seed % len(ALIAS_BASES)]
    target = ALIAS_TARGETS[(seed // len(ALIAS_BASES)) % len(ALIAS_TARGETS)]
    if kind == "localize":                         # the live pipeline's writer, on a recording
        case = make_case(base, case_dir, "tank", 0, mutate=False)
        out_dir = case.outputs[0].parent
        case.argv = ["localize", "--source", str(Path(case.inputs) / "em"), "--out", str(out_dir / "l.csv")]
        case.outputs = [out_dir / "l.csv"]
    else:
        case = make_case(base, case_dir, kind, kseed, mutate=False)
    if not case.outputs:
        return None
    out_dir = case.outputs[0].parent
    k = int(rng.integers(len(case.outputs)))
    output = case.outputs[k]
    files, inside = _inputs_named(case.argv, Path(case.inputs))
    victim, before = None, None
    if target in ("input", "symlink", "hardlink"):
        pool = files or inside                     # a dataset's files where it names no file itself
        if not pool:
            return None
        victim = pool[int(rng.integers(len(pool)))]
        path = {"input": victim, "symlink": out_dir / "link", "hardlink": out_dir / "hard"}[target]
        if target == "symlink":
            path.symlink_to(victim)
        elif target == "hardlink":
            os.link(victim, path)
    elif target == "dataset_file":
        if not inside:
            return None
        victim = path = inside[int(rng.integers(len(inside)))]
    elif target == "other_output":
        if len(case.outputs) < 2:
            return None
        path = case.outputs[(k + 1) % len(case.outputs)]
    elif target == "readonly":
        path = out_dir / ("keep" + output.suffix)
        path.write_bytes(before := b"keep\n")
        path.chmod(0o444)
    elif target == "socket":
        path = out_dir / "s.sock"
        s = socket.socket(socket.AF_UNIX)
        s.bind(str(path))
        case.held = s                              # open for the run, closed by run_alias_case
    elif target == "device":
        path = out_dir / "null"
        if os.geteuid() == 0:                      # a private /dev/null: nothing of the machine's at stake
            os.mknod(path, stat.S_IFCHR | 0o666, os.makedev(1, 3))
        else:
            return None
    else:
        path = out_dir / "fifo"
        os.mkfifo(path)
    case.argv = [str(path) if a == str(output) else a for a in case.argv]
    case.outputs = [o for o in case.outputs if o != output]       # judged here, not as a data file
    case.mutation = f"{kind}/{kseed}: output {output.name} -> {target} {path.name}"
    return AliasCase(case, target, path, victim, before)


def _drain(path: Path, stop: threading.Event) -> None:
    """A reader on a FIFO (opened without blocking, so a command that never opens it is not
    waited for), reading until told to stop."""
    fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK)
    try:
        while not stop.is_set():
            try:
                if not os.read(fd, 65536):
                    time.sleep(0.01)
            except BlockingIOError:
                time.sleep(0.01)
    finally:
        os.close(fd)


def run_alias_case(alias: AliasCase, timeout_s: float = 60.0) -> tuple[Outcome, str | None]:
    """Run it and judge it: (the outcome, the finding or None). Refused (one error line) is
    what an input, another output, a read-only file and a socket must get; a device or a FIFO
    may be refused or written in place, and must stay what it was, with no temporary left
    beside it; the inputs must be as they were (run_case's digest)."""
    import stat

    stop = threading.Event()
    reader = None
    if alias.target == "fifo":
        reader = threading.Thread(target=_drain, args=(alias.path, stop), daemon=True)
        reader.start()
    try:
        out = run_case(alias.case, timeout_s)
    finally:
        stop.set()
        if reader is not None:
            reader.join(5)
        held = getattr(alias.case, "held", None)
        if held is not None:
            held.close()
    if out.finding:
        return out, f"{out.result}: {out.detail[:300]}"
    if alias.target in ("device", "fifo"):
        mode = os.lstat(alias.path).st_mode
        still = stat.S_ISCHR(mode) if alias.target == "device" else stat.S_ISFIFO(mode)
        if not still:
            return out, f"the {alias.target} was replaced by {'a directory' if stat.S_ISDIR(mode) else 'a regular file'}"
        left = [p.name for p in alias.path.parent.iterdir() if p.name.startswith((f".{alias.path.name}.", f"{alias.path.name}."))]
        if left:
            return out, f"temporaries left beside the {alias.target}: {left}"
        return out, None
    if out.result != "error":
        return out, f"accepted (exit 0): the output was {alias.target} {alias.path.name}"
    if alias.before is not None and alias.path.read_bytes() != alias.before:
        return out, "the read-only file was replaced"
    return out, None


# -- connection floods on the live view (issue 21) ----------------------------------------------
# `localize --live --web` on a recording, under a service's descriptor limit (systemd's default
# soft limit is 1,024; the cases use 256, the same defect in a quarter of the flood), while another process floods the view: idle connections, requests that
# never finish, connect-and-close churn, garbage, and event streams held open. The run must end
# as it would alone: exit 0 and a complete estimates CSV.
FLOOD_MODES = ("idle", "slow", "churn", "garbage", "events")
FLOOD_SCRIPT = r"""
import os, random, resource, socket, sys, time
port, mode, n, seed = int(sys.argv[1]), sys.argv[2], int(sys.argv[3]), int(sys.argv[4])
resource.setrlimit(resource.RLIMIT_NOFILE, (n + 64, resource.getrlimit(resource.RLIMIT_NOFILE)[1]))
rng = random.Random(seed)
deadline = time.monotonic() + 30
while time.monotonic() < deadline:                 # until the view listens
    try:
        socket.create_connection(("127.0.0.1", port), timeout=1).close()
        break
    except OSError:
        time.sleep(0.05)
held, made, report = [], 0, sys.argv[5]
def one():
    global made
    s = socket.create_connection(("127.0.0.1", port), timeout=2)
    made += 1                                      # a connection the view had to take or refuse
    if mode == "slow":
        s.sendall(b"GET /state HTTP/1.1\r\nHost: x\r\n")
    elif mode == "garbage":
        s.sendall(bytes(rng.randrange(256) for _ in range(rng.randrange(1, 4096))))
    elif mode == "events":
        s.sendall(b"GET /events HTTP/1.1\r\nHost: x\r\n\r\n")
    return s
while True:                                        # until killed: the run ends it
    try:
        if mode == "churn":
            one().close()
        elif len(held) < n:
            held.append(one())
        else:
            time.sleep(0.05)
            continue
        if made % 16 == 0:
            with open(report + ".tmp", "w") as f:
                f.write(str(made))
            os.replace(report + ".tmp", report)
    except OSError:
        time.sleep(0.01)
"""


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def make_flood_case(base: Path, case_dir: Path, seed: int, duration_s: float = 4.0, limit: int = 256) -> tuple:
    """(the case, the flood's mode, its connection count, the view's port): more connections
    than the descriptor limit (``limit``) the run is given."""
    rng = np.random.default_rng([seed, 1153])
    mode = FLOOD_MODES[seed % len(FLOOD_MODES)]
    n = int(rng.integers(int(1.1 * limit), int(1.6 * limit)))
    port = _free_port()
    case = make_case(base, case_dir, "tank", 0, mutate=False)
    em, out = Path(case.inputs) / "em", Path(case_dir) / "out"
    case.argv = ["localize", "--live", "--tank", str(em / "tank.toml"), "--fake-sdr", str(em),
                 "--duration", f"{duration_s:g}", "--web", f"127.0.0.1:{port}", "--out", str(out / "live.csv")]
    case.outputs = [out / "live.csv"]
    case.mutation = f"live view flooded: {n} {mode} connections"
    return case, mode, n, port


def run_flood_case(case: Case, mode: str, n: int, port: int, timeout_s: float = 60.0, limit: int = 256) -> Outcome:
    """The run under a soft limit of ``limit`` descriptors (a service's: systemd's default is
    1,024; 256 makes the flood's work four times shorter) with the flood beside it, judged as
    any case."""
    import resource
    import subprocess

    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    report = Path(case.outputs[0]).parent / "flood-made"
    flood = subprocess.Popen([sys.executable, "-c", FLOOD_SCRIPT, str(port), mode, str(n), str(case.seed), str(report)],
                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    resource.setrlimit(resource.RLIMIT_NOFILE, (min(limit, hard), hard))
    try:
        out = run_case(case, timeout_s)
    finally:
        resource.setrlimit(resource.RLIMIT_NOFILE, (soft, hard))
        flood.kill()
        flood.wait()
        case.flood_made = int(report.read_text()) if report.exists() else 0
    # the flood must have been one: connections made (each taken or refused by the view) at
    # least half the run's descriptors, a rate no browser has (the mutation test in
    # tests/test_fuzz.py shows such a flood ends an unbounded view's run)
    if not out.finding and case.flood_made < limit // 2:
        return Outcome(case, "no flood", f"the flood made {case.flood_made} of {n} connections", out.seconds)
    # ... and the pipeline must not have felt it: asyncio's accept errors are logged with a
    # traceback when the descriptors run out
    if out.result == "ok" and re.search(r"Traceback|Too many open files|Errno 24", out.stderr):
        first = next(ln for ln in out.stderr.splitlines() if re.search(r"Traceback|Too many|Errno 24", ln))
        return Outcome(case, "flooded", f"the run felt the flood: {first}", out.seconds)
    return out


# -- install-service with hostile strings (issue 21) --------------------------------------------
# A unit file is a list of directives, one a line: a string the user gives (a record root, an
# output, an option after --) must end up inside ExecStart= as the one argument it was, or be
# refused in one line; never a directive of its own, never a systemd specifier (%h) expanded.
SERVICE_STRINGS = ["/tmp/rec\nExecStartPre=/bin/rm -rf /", "/tmp/e.csv\rExecStopPost=/bin/sh", "/tmp/%h/rec",
                   "/tmp/$HOME/rec", "/tmp/a b/rec", "/tmp/it's", '/tmp/"q"', "/tmp/back\\slash", "/tmp/x;reboot",
                   "/tmp/tab\there", "/tmp/\u00e9\u4e2d", "/tmp/del\x7f", "/tmp/" + "x" * 300]
SERVICE_OPTIONS = ["--record-root", "--out", "--tank"]       # --tank: a folder of that name holds it


def make_service_case(base: Path, case_dir: Path, seed: int) -> tuple:
    """(the case, the hostile string): `install-service` into the case's unit folder."""
    case = make_case(base, case_dir, "tank", 1, mutate=False)          # `check TANK`: the files
    tank = Path(case.inputs) / "files" / "tank.toml"
    unit_dir = Path(case_dir) / "out" / "units"
    unit_dir.mkdir()
    value = SERVICE_STRINGS[seed % len(SERVICE_STRINGS)]
    option = SERVICE_OPTIONS[(seed // len(SERVICE_STRINGS)) % len(SERVICE_OPTIONS)]
    if option == "--tank":
        folder = Path(case_dir) / "out" / value.removeprefix("/tmp/")
        try:
            folder.mkdir(parents=True)
        except OSError:                       # a name this file system refuses: a plain one
            folder = Path(case_dir) / "out" / "plain"
            folder.mkdir()
        value = str(folder)
        tank = Path(shutil.copy(tank, folder / "tank.toml"))
        argv = ["install-service", "--tank", str(tank), "--user", "root", "--unit-dir", str(unit_dir)]
    else:
        argv = ["install-service", "--tank", str(tank), "--user", "root", "--unit-dir", str(unit_dir), option, value]
    case.argv, case.outputs = argv, []
    case.mutation = f"install-service {option} {value!r}"
    case.unit_dir = unit_dir
    return case, value


def judge_service(case: Case, value: str, out: Outcome) -> str | None:
    """None when the string was refused in one line with nothing written, or written as one
    argument of ExecStart= (the directives a clean unit has, no more; the string back, quotes,
    %% and $$ undone as systemd undoes them, from the ExecStart line: systemd.service(5)
    expands $VAR there, so a bare $ is not the string given)."""
    import shlex

    units = list(case.unit_dir.iterdir())
    if out.finding:
        return f"{out.result}: {out.detail[:300]}"
    if out.result == "error":
        return f"refused, but wrote {[u.name for u in units]}" if units else None
    if len(units) != 1:
        return f"exit 0 and {len(units)} unit files"
    lines = units[0].read_text().splitlines()
    keys = {ln.split("=", 1)[0] for ln in lines if "=" in ln and not ln.startswith("#")}
    clean = {"Description", "Wants", "After", "Type", "User", "SupplementaryGroups", "WorkingDirectory",
             "ExecStart", "Restart", "RestartSec", "KillSignal", "TimeoutStopSec", "Nice", "Environment", "WantedBy"}
    if keys != clean:
        return f"directives not of a clean unit: {sorted(keys - clean)}"
    exec_start = next(ln for ln in lines if ln.startswith("ExecStart="))[len("ExecStart="):]
    args = [a.replace("%%", "%").replace("$$", "$") for a in shlex.split(exec_start)]
    if any("$" in a.replace("$$", "") for a in shlex.split(exec_start)):
        return f"a $ systemd would expand: {exec_start[:300]}"
    if not any(a == value or a.startswith(value + "/") for a in args):
        return f"the string is not one argument of ExecStart: {exec_start[:300]}"
    return None


# -- the absurd inputs, each a case that must be refused (issue 21) ---------------------
# Well-typed values outside any table that were taken without a word or gave a traceback: each
# is made from a base case by one edit and must end in one error line saying the expected
# words; an exit 0 is "absurd input accepted". (A generic mutation reaches these only by chance,
# and the judge of a generic case cannot tell 1_000 read as 1000 from a number.)
def _edit(path: Path, old: str, new: str, count: int = 1) -> None:
    text = path.read_text()
    if old not in text:
        raise ValueError(f"{path.name}: {old!r} not found")
    path.write_text(text.replace(old, new, count))


def _truth_underscore(case):
    p = Path(case.inputs) / "em" / "truth.csv"
    lines = p.read_text().splitlines()
    cells = lines[1].split(",")
    cells[1] = cells[1].replace(".", "_", 1) if "." in cells[1] else cells[1] + "_0"
    lines[1] = ",".join(cells)
    p.write_text("\n".join(lines) + "\n")


def _trajectory_above_water(case):
    p = Path(case.inputs) / "files" / "trajectory.csv"
    lines = p.read_text().splitlines()
    lines[3] = ",".join(lines[3].split(",")[:3] + ["-0.5"])
    p.write_text("\n".join(lines) + "\n")


def _float_wav_with_nan(case):
    import soundfile

    p = Path(case.inputs) / "ac" / "audio.wav"
    x, fs = soundfile.read(str(p), dtype="float32")
    x[len(x) // 3] = np.nan
    soundfile.write(str(p), x, fs, subtype="FLOAT")


ABSURD = [
    # (name, base kind and seed, the edit, what the one error line must say)
    ("CSV number with an underscore", ("truth", 0), _truth_underscore, "not a number"),
    ("trajectory above the water", ("trajectory", 0), _trajectory_above_water, "above the water"),
    ("plane 100 m deep in a 1.2 m tank", ("truth", 0),
     lambda c: _edit(Path(c.inputs) / "em" / "dataset.toml", "plane_depth_m = 0.4", "plane_depth_m = 100.0"),
     "plane_depth_m"),
    ("cu8 start_s of 1e300", ("cu8", 0),
     lambda c: _edit(Path(c.inputs) / "cu8" / "dataset.toml", 'format = "cu8"', 'format = "cu8"\nstart_s = 1e300'),
     "start_s"),
    ("float WAV with a NaN sample", ("wav", 0), _float_wav_with_nan, "not numbers"),
    ("scenario with no plumes", ("scenario", 0),
     lambda c: _edit(Path(c.inputs) / "files" / "scenario.toml", "plumes = [", "plumes = []  # ["),
     "plumes"),
    ("a 200 kB mission value", ("mission", 0),
     lambda c: _edit(Path(c.inputs) / "files" / "mission.toml", 'action = "hold"', f'action = "{"Y" * 200_000}"'),
     "action"),
    ("--start-near nan nan", ("truth", 0), lambda c: c.argv.extend(["--start-near", "nan", "nan"]), "--start-near"),
    ("track --localization noise:1e6", ("vehicle", 0), lambda c: c.argv.extend(["--localization", "noise:1e6"]),
     "noise:SIGMA"),
]


def make_absurd_case(base: Path, case_dir: Path, k: int) -> tuple:
    """(the case, the words its error must say) of ABSURD[k]."""
    name, (kind, seed), edit, said = ABSURD[k]
    case = make_case(base, case_dir, kind, seed, mutate=False)
    edit(case)
    case.mutation = name
    return case, said


def judge_absurd(said: str, out: Outcome) -> str | None:
    if out.result == "error" and said in out.detail and len(out.detail) < 800:
        return None
    if out.result == "ok":
        return "absurd input accepted (exit 0)"
    return f"{out.result}, not one short error saying {said!r}: {out.detail[:300]}"


def put_back(monkeypatch, module: str, function: str, old: str, new: str) -> None:
    """Re-introduce a defect in ``module.function`` (``Class.method`` too): its source with
    ``old`` replaced by ``new``, compiled in its module and set in place of the original
    wherever the original is bound (modules that imported it by name included)."""
    import importlib
    import inspect
    import textwrap

    mod = importlib.import_module(module)
    owner, name = mod, function
    if "." in function:
        cls, name = function.split(".")
        owner = getattr(mod, cls)
    original = getattr(owner, name)
    source = textwrap.dedent(inspect.getsource(original))
    if old not in source:
        raise ValueError(f"{module}.{function}: {old!r} not in its source")
    scope: dict = {}
    exec(compile(source.replace(old, new, 1), inspect.getsourcefile(original), "exec"), mod.__dict__, scope)
    monkeypatch.setattr(owner, name, scope[name])
    for other in list(sys.modules.values()):
        if other is not None and other is not owner and getattr(other, name, None) is original:
            monkeypatch.setattr(other, name, scope[name])


# -- issue 32's classes -------------------------------------------------------------------------
# Each class below is generated from a seed, judged by what must hold, and has a mutation test
# in tests/test_fuzz.py that puts the defect back and checks the class finds it.

def _fresh(case_dir: Path) -> Path:
    shutil.rmtree(case_dir, ignore_errors=True)
    case_dir.mkdir(parents=True)
    return case_dir


def make_fake_alias_case(base: Path, case_dir: Path, seed: int) -> Case:
    """`localize --live --fake-sdr DS` / `--fake-mic DS` with --out one of DS's own files (the
    one the fake input plays, its manifest, its tank...): run_case's judge wants it refused
    with the dataset untouched ("touched" when the recording was replaced)."""
    rng = np.random.default_rng(seed)
    flag, sub = (("--fake-sdr", "em"), ("--fake-mic", "ac"))[seed % 2]
    ds = _fresh(case_dir) / "ds"
    shutil.copytree(base / sub, ds)
    names = sorted(p.name for p in ds.iterdir() if p.is_file())
    name = names[int(rng.integers(len(names)))]
    argv = ["localize", "--live", "--tank", str(ds / "tank.toml"), flag, str(ds), "--duration", "0.5",
            "--out", str(ds / name)]
    return Case("fake_alias", seed, f"{flag} DS --out DS/{name}", argv, inputs=ds)


def make_long_name_case(base: Path, case_dir: Path, seed: int) -> Case:
    """replay --out NAME with a legal name of 200-255 bytes (it failed from 234 on: the
    temporary's name was longer than NAME_MAX). Judged by judge_long_name: it must succeed."""
    length = 200 + (seed * 13) % 56
    root = _fresh(case_dir)
    shutil.copytree(base / "em", root / "em")
    name = "e" * (length - 4) + ".csv"
    out = root / "out" / name
    return Case("long_name", seed, f"--out of {length} bytes", ["replay", str(root / "em"), "--out", str(out),
                                                                  "--no-progress"], [out], root / "em")


def judge_long_name(out: Outcome) -> str | None:
    return None if out.result == "ok" else f"{out.result}: {out.detail.splitlines()[0][:200] if out.detail else ''}"


# (the command, the modules an extra provides that are made absent, the extra the line names)
ABSENT_EXTRAS = [
    (["calibrate", "--sweep", "{grid}", "--gantry", "sim", "--simulate-rf", "--out", "{out}/swc"], ("can",), "can"),
    (["explore", "campaign", "{scenario}", "--runs", "2", "--out", "{out}/camp"],
     ("dask", "dask.distributed", "distributed"), "campaign"),
    (["localize", "--source", "{em}", "--mavlink", "udpout:127.0.0.1:9", "--wait", "0.2"], ("pymavlink",), "mavlink"),
]


@contextlib.contextmanager
def modules_absent(names):
    """While inside, ``import NAME`` fails as for a package that is not installed
    (ModuleNotFoundError: None in sys.modules)."""
    saved = {n: sys.modules.get(n, _ABSENT) for n in names}
    for n in names:
        sys.modules[n] = None
    try:
        yield
    finally:
        for n, m in saved.items():
            if m is _ABSENT:
                sys.modules.pop(n, None)
            else:
                sys.modules[n] = m


_ABSENT = object()


def make_absent_extra_case(base: Path, case_dir: Path, k: int) -> tuple:
    """ABSENT_EXTRAS[k] as a case: (case, the modules to make absent, the extra)."""
    argv_t, modules, extra = ABSENT_EXTRAS[k % len(ABSENT_EXTRAS)]
    root = _fresh(case_dir)
    shutil.copytree(base / "em", root / "em")
    shutil.copytree(base / "files", root / "files")
    out = root / "out"
    fill = {"{grid}": str(root / "files" / "grid.toml"), "{scenario}": str(root / "files" / "scenario.toml"),
            "{em}": str(root / "em"), "{out}": str(out)}
    def filled(a: str) -> str:
        for key, value in fill.items():
            a = a.replace(key, value)
        return a

    argv = [filled(a) for a in argv_t]
    outputs = [Path(a) for a in argv if a.startswith(str(out))]
    return Case("absent_extra", k, f"{argv[0]} without {modules[0]}", argv, outputs, root), modules, extra


def run_absent_extra_case(case: Case, modules, extra: str, timeout_s: float = 60.0) -> tuple:
    """(outcome, problem): one error line naming the extra to install, nothing made."""
    with modules_absent(modules):
        out = run_case(case, timeout_s)
    if out.finding:
        return out, f"{out.result}: {out.detail.splitlines()[0][:200] if out.detail else ''}"
    if out.result != "error" or f"pip install 'hippoloc[{extra}]'" not in out.detail:
        return out, f"{out.result}, not the extra named: {out.detail[:200]}"
    made = [str(p) for p in case.outputs if p.exists()] + ([str(p) for p in (case.inputs / "out").iterdir()]
                                                           if (case.inputs / "out").exists() else [])
    return out, (f"made {made}" if made else None)


# SIGINT while these are imported (the program's first seconds): hippoloc.cli is the entry's own
# import; the others come in as it and the commands' modules load
IMPORT_POINTS = ["hippoloc.cli", "hippoloc.commandline", "numpy", "hippoloc.localization.commands", "hippoloc.em.commands",
                 "hippoloc.control.commands", "hippoloc.explore.commands"]
IMPORT_SIGNAL_SCRIPT = r"""
import os, signal, sys
# Ctrl-C as a terminal delivers it: a process started in the background by a non-interactive
# shell (a CI runner's) inherits SIGINT ignored, and Python then installs no handler for it
signal.signal(signal.SIGINT, signal.default_int_handler)
target, entry = sys.argv[1], sys.argv[2]
sent = []
class Trap:                # sees every import, importlib's included, as it is looked for
    def find_spec(self, name, path=None, target_=None):
        if name == target and not sent:
            sent.append(1)
            os.kill(os.getpid(), signal.SIGINT)
        return None
sys.meta_path.insert(0, Trap())
sys.argv = ["hippoloc", "--help"]
if entry == "launch":
    from hippoloc.launch import main
else:                      # what the `hippoloc` script ran before (a mutation test's defect)
    from hippoloc.cli import main
sys.exit(main())
"""


def run_import_signal_case(seed: int, entry: str = "launch", timeout_s: float = 60.0) -> tuple:
    """(where the signal came, problem): exit 130 and the one line "hippoloc: interrupted"."""
    import subprocess

    target = IMPORT_POINTS[seed % len(IMPORT_POINTS)]
    r = subprocess.run([sys.executable, "-c", IMPORT_SIGNAL_SCRIPT, target, entry], capture_output=True,
                       text=True, timeout=timeout_s, cwd=REPO, env=dict(os.environ, PYTHONPATH=str(REPO)))
    if r.returncode == 130 and r.stderr.strip() == "hippoloc: interrupted":
        return target, None
    if r.returncode == 0 and "usage:" in r.stdout:
        return target, "no signal was sent: the point is not imported on the way (the class tests nothing)"
    return target, f"exit {r.returncode}: {r.stderr.strip().splitlines()[-1][:200] if r.stderr.strip() else ''}"


def run_stranger_ack_case(seed: int) -> str | None:
    """A link whose far end (tests/mavlink_router.py) has strangers acknowledge the commands
    (seeded: who, how, in which order; whether the autopilot answers and really arms). Must
    hold: arm() is True exactly when the autopilot accepted and its heartbeat says armed;
    set_mode() succeeds exactly when the autopilot accepted it. None, or what went wrong."""
    from mavlink_router import ACCEPTED, DENIED, Router

    from hippoloc.drivers.mavlink_link import MavlinkLink
    from hippoloc.errors import HippolocError

    rng = np.random.default_rng(seed)
    others = [(str(rng.choice(["stranger", "companion"])), int(rng.choice([ACCEPTED, DENIED])))
              for _ in range(int(rng.integers(1, 3)))]
    own = [] if rng.random() < 0.25 else [("autopilot", int(rng.choice([ACCEPTED, DENIED])))]
    answers = others + own if rng.random() < 0.5 else own + others
    arms_on = bool(rng.random() < 0.7)
    router = Router(lambda cmd: answers, arms_on=arms_on)
    link = MavlinkLink(f"udpout:127.0.0.1:{router.port}")
    try:
        link.wait_autopilot(5.0)
        accepted = bool(own) and own[0][1] == ACCEPTED
        got = link.arm(True, timeout_s=1.5)
        if got != (accepted and arms_on):
            return f"answers {answers}, arms {arms_on}: arm() said {got}"
        try:
            link.set_mode("GUIDED", timeout_s=1.0)
            moded = True
        except HippolocError:
            moded = False
        if moded != accepted:
            return f"answers {answers}: set_mode {'went on' if moded else 'failed'}"
        return None
    finally:
        link.close()
        router.close()


def run_concurrent_campaigns_case(scenario: Path, case_dir: Path, seed: int) -> str | None:
    """Two campaigns into one folder at once (threads of this process: flock treats each open
    as its own, as two processes). Must hold: the two do not write at once (one is refused
    naming the folder being written, or they ran one after the other), and runs.jsonl holds
    each run once. (Two real processes: tests/test_explore.py.)"""
    import json as _json

    from hippoloc.errors import HippolocError
    from hippoloc.explore.campaigns import explore_campaign

    root = _fresh(case_dir)
    short = root / "s.toml"          # the scenario cut to 20 s: the class is the writers, not the runs
    short.write_text(re.sub(r"(?m)^duration_s = .*$", "duration_s = 20.0", Path(scenario).read_text(), count=1))
    scenario, out = short, root / "camp"
    runs = 8 + seed % 3
    results: list = []

    spans: list = []

    def one():
        t0 = time.monotonic()
        try:
            explore_campaign(scenario, ["random"], runs, out, serial=True)
            results.append("ok")
        except HippolocError as exc:
            results.append(str(exc))
        spans.append((t0, time.monotonic()))

    # the second starts once the first has recorded a run, so that the two overlap whatever
    # the machine's speed (the first has most of its runs still to do)
    threads = [threading.Thread(target=one) for _ in range(2)]
    threads[0].start()
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and threads[0].is_alive() and not (
            (out / "runs.jsonl").exists() and (out / "runs.jsonl").read_text().count("\n") >= 1):
        time.sleep(0.002)
    threads[1].start()
    for t in threads:
        t.join(timeout=300)
    seeds = [_json.loads(line)["seed"] for line in (out / "runs.jsonl").read_text().splitlines()]
    if sorted(seeds) != list(range(runs)):
        return f"runs.jsonl holds seeds {seeds} for {runs} runs ({results})"
    if results.count("ok") == 2:
        # both wrote; at once, one's rewrite of runs.jsonl hid the other's appends (runs lost
        # or computed twice, the file looking whole): overlapping spans are the defect
        (a0, a1), (b0, b1) = spans
        return None if a1 <= b0 or b1 <= a0 else f"two campaigns wrote the folder at once ({seeds})"
    refused = [r for r in results if r != "ok"]
    if len(refused) != 1 or "is being written here by" not in refused[0]:
        return f"not one refusal naming the writer: {results}"
    return None
