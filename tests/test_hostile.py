"""Hostile and broken input: every campaign YAML, archive CSV and CX-1 line either works or is
one clear user error; never a traceback, a hang or unbounded memory (issue 12, deliverable 4).

The hypothesis tests are derandomized (the same examples on every run) and count their inputs
and outcomes in ``OUTCOMES``; the last test checks the total and prints it.
"""

from __future__ import annotations

import os
import re
import shutil
import time
from collections import Counter
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from pipeline.acquisition import ArchiveError, check_archive, import_archive
from pipeline.config import Campaign, ConfigError, parse_campaign
from pipeline.core import FrameStatus, UserError
from plugins.base import SensorContext
from plugins.cx1 import DEFAULT_FORMAT, MAX_LINE_BYTES, CX1Tilt, LineError, parse_line
from plugins.emulators.cx1 import PtyTransport, sentence
from stores import CampaignStore
from tests.conftest import ROOT, run_cli
from tests.test_archive import CAMPAIGN, write_archive

OUTCOMES: Counter = Counter()          # (test, outcome) → generated inputs
MIN_INPUTS = 2000
HOSTILE = settings(deadline=None, derandomize=True, database=None,
                   suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large,
                                          HealthCheck.function_scoped_fixture])
LAB = (ROOT / "configs" / "lab-9.75m.yaml").read_text()


def one_line(message: str) -> bool:
    return "\n" not in message and "\r" not in message and "Traceback" not in message


# ---- campaign YAML ---------------------------------------------------------------------------

BAD_VALUES = [
    "", "~", ".nan", "-.inf", "1e400", "-1", "0", "99999999999999999999999999999", "1.5",
    "[]", "{}", "[[1, 2], [3]]", "'x'", '"\\u0000"', "\"a\\nb\"", "true", "ü∑é😀", "!!binary aGk=",
    "*nowhere", "&a [*a]", "&b {k: *b}", "!!python/object:os.system {}", "!!timestamp 2026-01-01",
    "{plugin: cx1}", "[{}, {}]", "10min", "'" + "9" * 5000 + "d'", "- x", "\t1", "|\n  block",
    "[1e308, 1e308, 1e308]", "[[.nan, 0, 0], [0, .nan, 0], [0, 0, .nan]]", "0x1F", "0o17",
    "!!float abc", "? [a, b]\n  : c", "{a: 1, a: 2}", "[" * 400 + "]" * 400,
]
BAD_KEYS = ["", "widht", "plugin", "1", "~", "\"a\\nb\"", "ü", "[a]", "<<", "name", "camera", "'\t'"]
LAUGHS = ("a: &a [lol, lol, lol, lol, lol, lol, lol, lol, lol]\n"
          + "".join(f"{chr(98 + i)}: &{chr(98 + i)} [{', '.join(['*' + chr(97 + i)] * 9)}]\n"
                    for i in range(8))
          + "name: *i\n")


def _mutate_line(line: str, kind: str, value: str, key: str) -> list[str]:
    """One YAML-ish mutation of one line of the campaign."""
    head, sep, _ = line.partition(":")
    indent = line[: len(line) - len(line.lstrip())]
    if kind == "delete":
        return []
    if kind == "value" and sep:
        return [f"{head}: {value}"]
    if kind == "key" and sep:
        return [f"{indent}{key}:{line.partition(':')[2]}"]
    if kind == "duplicate":
        return [line, line]
    if kind == "tab":
        return [line.replace("  ", "\t", 1)]
    if kind == "dedent":
        return [line.lstrip()]
    if kind == "insert":
        return [line, f"{indent}{key}: {value}"]
    return [line]


@st.composite
def campaign_texts(draw) -> str:
    """The lab campaign with a few line mutations, or a wholly hostile document."""
    shape = draw(st.sampled_from(["mutate"] * 6 + ["root", "laughs", "text", "binary", "truncate"]))
    if shape == "root":
        return draw(st.sampled_from(["", "~", "42", "- a\n- b", "'just a string'", "[1, 2]",
                                     "--- \n...\n", "a: 1\n---\nb: 2\n", "%YAML 9.9\n---\n{}"]))
    if shape == "laughs":
        return LAUGHS + draw(st.sampled_from(["", "camera: *h\n", "targets: {m: *g}\n"]))
    if shape == "text":
        return draw(st.text(max_size=300))
    if shape == "binary":
        return draw(st.binary(max_size=300)).decode("latin-1")
    if shape == "truncate":
        return LAB[: draw(st.integers(0, len(LAB)))]
    lines = LAB.splitlines()
    for _ in range(draw(st.integers(1, 4))):
        i = draw(st.integers(0, len(lines) - 1))
        kind = draw(st.sampled_from(["delete", "value", "value", "value", "key", "duplicate",
                                     "tab", "dedent", "insert"]))
        lines[i:i + 1] = _mutate_line(lines[i], kind, draw(st.sampled_from(BAD_VALUES)),
                                      draw(st.sampled_from(BAD_KEYS)))
    return "\n".join(lines) + "\n"


def _check_campaign(text: str) -> str:
    """'works' or 'user error'; anything else fails the test."""
    started = time.monotonic()
    try:
        parse_campaign(text, "hostile.yaml")
        outcome = "works"
    except ConfigError as exc:
        assert one_line(str(exc)), repr(str(exc))
        assert str(exc).startswith("hostile.yaml"), str(exc)
        outcome = "user error"
    assert time.monotonic() - started < 5, "parse_campaign took over 5 s"
    return outcome


@settings(HOSTILE, max_examples=1200)
@given(campaign_texts())
def test_campaign_yaml_is_a_campaign_or_one_line_config_error(text):
    OUTCOMES["campaign yaml", _check_campaign(text)] += 1


@pytest.mark.parametrize("text", [
    LAUGHS,                                               # billion laughs
    "name: &x [*x]\n",                                    # a recursive alias
    LAB.replace("width: 2592", "width: 2592\n  width: 2592"),
    LAB.replace("  plugin: cx1", "\tplugin: cx1"),
    "name: \x00\n",                                       # a control character
    "name: " + "[" * 5000 + "]" * 5000 + "\n",              # nested past the recursion limit
    "\"na\\nme\": x\n" + LAB,                                # a key with a line break
    LAB.replace("rate_hz: 100", "rate_hz: .nan"),
    LAB.replace("rate_hz: 100", "rate_hz: 0"),             # was a ZeroDivisionError at acquire
    LAB.replace("name: lab-9.75m", "name: !!float abc"),    # PyYAML's own ValueError
])
def test_known_hostile_campaigns_are_one_line_errors(text):
    assert _check_campaign(text) == "user error"


def test_a_sane_mutation_still_works():
    """The generator's base is valid: mutations are the only reason for errors."""
    assert isinstance(parse_campaign(LAB, "lab.yaml"), Campaign)


@pytest.mark.parametrize("content", [
    LAUGHS.encode(), b"\xff\xfe\x00b\x00i\x00n", b"name: [unclosed\n",
    b"\x89PNG\r\n\x1a\n\x00\x00", LAB.replace("height: 2048", "height: .inf").encode(),
])
def test_cli_validate_exits_2_with_one_line(tmp_path, content):
    path = tmp_path / "hostile.yaml"
    path.write_bytes(content)
    out = run_cli("validate", str(path), timeout=60)
    assert out.returncode == 2, out.stderr
    assert "Traceback" not in out.stderr
    assert len(out.stderr.strip().splitlines()) == 1, out.stderr
    assert str(path) in out.stderr
    OUTCOMES["cli validate", "user error"] += 1


# ---- archive CSVs ----------------------------------------------------------------------------

GOOD_TIME = "2026-06-01T08:00:00.000007Z"
BAD_CELLS = ["", " ", "yesterday", "2026-06-01T08:00:00", "2026-13-01T08:00:00Z", "9" * 400,
             "nan", "inf", "-0", "1e999", "0x10", "\x00", "\"", "\"\"", "a\"b", "é", "\ufeff",
             "../x.png", "/etc/passwd", "frames/0000.png", "frames/\x00.png", GOOD_TIME,
             "2026-06-01T08:00:00+25:00", "x" * 70_000]
CSV_FILES = {"frames.csv": ["time", "capture", "file"],
             "tilt.csv": ["time", "tilt_x_deg", "tilt_y_deg", "temperature_c"],
             "lvdt.csv": ["time", "displacement_mm"]}


@st.composite
def csv_contents(draw) -> tuple[str, bytes]:
    """(file name, bytes): a header (mutated) and rows of good and hostile cells."""
    name = draw(st.sampled_from(sorted(CSV_FILES)))
    header = list(CSV_FILES[name])
    if draw(st.booleans()):
        op = draw(st.sampled_from(["drop", "extra", "rename", "swap", "dup"]))
        i = draw(st.integers(0, len(header) - 1))
        if op == "drop":
            del header[i]
        elif op == "extra":
            header.append(draw(st.sampled_from(["note", "", "time"])))
        elif op == "rename":
            header[i] = header[i].upper()
        elif op == "swap":
            header.reverse()
        else:
            header.insert(i, header[i])
    good = {"time": GOOD_TIME, "capture": "0", "file": "frames/0000.png"}
    cell = st.one_of(st.sampled_from(BAD_CELLS), st.text(max_size=20), st.just("GOOD"))
    rows = []
    for _ in range(draw(st.integers(0, 5))):
        width = len(header) + draw(st.sampled_from([0, 0, 0, -1, 1]))
        row = [draw(cell) for _ in range(max(width, 0))]
        row = [good.get(header[j], "1.5") if c == "GOOD" and j < len(header) else c
               for j, c in enumerate(row)]
        rows.append(",".join(row))
    newline = draw(st.sampled_from(["\n", "\r\n", "\r"]))
    text = newline.join([",".join(header), *rows]) + draw(st.sampled_from(["", newline]))
    data = text.encode("utf-8", errors="surrogatepass")
    if draw(st.booleans()):
        data = b"\xef\xbb\xbf" + data                                    # a BOM
    if draw(st.integers(0, 9)) == 0:
        data = draw(st.binary(max_size=200))
    return name, data


@pytest.fixture(scope="module")
def base_archive(tmp_path_factory) -> Path:
    return write_archive(tmp_path_factory.mktemp("hostile") / "BASE")


def _archive_with(base: Path, parent: Path, name: str, data: bytes) -> Path:
    root = parent / f"A{len(list(parent.iterdir()))}"
    shutil.copytree(base, root)
    (root / name).write_bytes(data)
    return root


@settings(HOSTILE, max_examples=700)
@given(csv_contents())
def test_archive_csvs_check_or_give_one_line_archive_error(base_archive, tmp_path, content):
    name, data = content
    root = _archive_with(base_archive, tmp_path, name, data)
    try:
        check_archive(root)
        outcome = "works"
    except ArchiveError as exc:
        assert one_line(str(exc)), repr(str(exc))
        assert str(root / name) in str(exc) or str(root) in str(exc), str(exc)
        outcome = "user error"
    OUTCOMES["archive csv", outcome] += 1
    shutil.rmtree(root)


@settings(HOSTILE, max_examples=60)
@given(st.lists(st.sampled_from(["frames/0000.png", "frames/0001.png", "frames/nope.png", "",
                                 "frames", "campaign.yaml", "tilt.csv", "frames/../frames/0002.png",
                                 "../BASE/frames/0000.png", "/etc/passwd", "frames/\x00.png",
                                 "frames\\0003.png", "x" * 300]), min_size=1, max_size=6))
def test_frame_entries_import_or_give_one_line_error(base_archive, tmp_path, files):
    rows = [f"2026-06-01T08:00:0{i}.000000Z,{i},{f}" for i, f in enumerate(files)]
    text = "time,capture,file\n" + "\n".join(rows) + "\n"
    root = _archive_with(base_archive, tmp_path, "frames.csv", text.encode())
    store = CampaignStore.create(root / "store.zarr")
    try:
        report = import_archive(root, store)
        assert report.frames_added == len(set(zip(rows, files)))
        outcome = "works"
    except UserError as exc:
        assert isinstance(exc, ArchiveError) and one_line(str(exc)), repr(str(exc))
        assert store.sections() == []
        outcome = "user error"
    OUTCOMES["frame entries", outcome] += 1
    shutil.rmtree(root)


# ---- path safety ----------------------------------------------------------------------------

@pytest.mark.parametrize("entry", ["../x.png", "/etc/passwd", "frames/../../x.png", "LINK/0000.png",
                                   "frames/escape.png"])
def test_frame_files_leaving_the_archive_are_refused(tmp_path, entry):
    archive = write_archive(tmp_path / "A")
    outside = tmp_path / "outside"
    outside.mkdir()
    cv2.imwrite(str(outside / "0000.png"), np.zeros((48, 64), np.uint8))
    (archive / "LINK").symlink_to(outside, target_is_directory=True)        # a folder link out
    (archive / "frames/escape.png").symlink_to(outside / "0000.png")       # a file link out
    (archive / "frames.csv").write_text(f"time,capture,file\n{GOOD_TIME},0,frames/0000.png\n"
                                        f"2026-06-01T08:00:01Z,0,{entry}\n")
    with pytest.raises(ArchiveError, match=r"frames\.csv:3: .*leaves the archive folder") as err:
        check_archive(archive)
    assert one_line(str(err.value))


def test_a_symlink_inside_the_archive_is_fine(tmp_path, tmp_path_factory):
    archive = write_archive(tmp_path / "A")
    (archive / "frames/alias.png").symlink_to(archive / "frames/0001.png")
    (archive / "frames.csv").write_text(f"time,capture,file\n{GOOD_TIME},0,frames/alias.png\n")
    check_archive(archive)


@pytest.mark.parametrize("calibration", ["../elsewhere", "/etc", "LINK"])
def test_camera_calibration_leaving_the_archive_is_refused(tmp_path, calibration):
    archive = write_archive(tmp_path / "A")
    outside = tmp_path / "elsewhere"
    outside.mkdir()
    (archive / "LINK").symlink_to(outside, target_is_directory=True)
    yaml_text = CAMPAIGN.replace("  height: 48\n", f"  height: 48\n  calibration: {calibration}\n")
    (archive / "campaign.yaml").write_text(yaml_text)
    with pytest.raises(ArchiveError, match=r"campaign\.yaml:6: camera\.calibration: .*leaves the archive"):
        check_archive(archive)


# ---- images ---------------------------------------------------------------------------------

def _import_with_frame(tmp_path, write) -> tuple[CampaignStore, list[str]]:
    archive = write_archive(tmp_path / "A")
    write(archive / "frames/0002.png")
    store = CampaignStore.create(tmp_path / "store.zarr")
    report = import_archive(archive, store)
    assert report.frames_added == 6 and report.unreadable == 1
    assert store.frame_index("camera").status.tolist()[2] == FrameStatus.UNREADABLE
    assert not store.read_frame("camera", 2).any()
    return store, [e["message"] for e in store.events() if e["kind"] == "unreadable"]


def test_truncated_png_is_flagged_and_the_import_goes_on(tmp_path):
    def truncate(path):
        path.write_bytes(path.read_bytes()[:60])
    _, messages = _import_with_frame(tmp_path, truncate)
    assert len(messages) == 1 and "0002.png" in messages[0]


def test_frame_of_another_size_is_flagged(tmp_path):
    _, messages = _import_with_frame(
        tmp_path, lambda p: cv2.imwrite(str(p), np.ones((40, 64), np.uint8)))
    assert "(40, 64)" in messages[0] and "differs" in messages[0]


def test_frame_of_another_bit_depth_is_flagged(tmp_path):
    _, messages = _import_with_frame(
        tmp_path, lambda p: cv2.imwrite(str(p), np.ones((48, 64), np.uint16) * 300))
    assert "uint16" in messages[0] and "differs" in messages[0]


def test_float_image_is_flagged(tmp_path):
    def float_tiff(path):
        cv2.imwrite(str(path.with_suffix(".tiff")), np.ones((48, 64), np.float32))
        path.unlink()
        path.with_suffix(".tiff").rename(path)
    _, messages = _import_with_frame(tmp_path, float_tiff)
    assert "unsupported pixel type float32" in messages[0]


def test_text_file_named_png_is_flagged(tmp_path):
    _, messages = _import_with_frame(tmp_path, lambda p: p.write_text("hello, not pixels\n" * 50))
    assert "cannot read image" in messages[0]


# ---- CX-1 lines ------------------------------------------------------------------------------

PATTERN = re.compile(DEFAULT_FORMAT)
VENDOR = re.compile(r"T=(?P<time>\S+) X=(?P<tilt_x_deg>\S+) Y=(?P<tilt_y_deg>\S+)")
GOOD_LINE = sentence(0.1, -0.2, 20.0).strip()
FRAGMENTS = [GOOD_LINE, "$CX1,", "*", "\r", "\n", "\x00", "+1e999", "nan", "-0", "9" * 400, ",",
             "T=1e400 X=1 Y=1", "T=nan X=1 Y=2", "T=0001-01-01 X=1 Y=1", "T=9999-12-31T23:59:59+14:00",
             "X=inf Y=-inf", "T=1 X=1e308 Y=1", "\ufffd", "$CX1,+1.0,+1.0,20.00*ZZ"]


@st.composite
def cx1_lines(draw) -> bytes:
    parts = draw(st.lists(st.one_of(st.binary(max_size=40),
                                    st.sampled_from(FRAGMENTS).map(str.encode)), max_size=8))
    if draw(st.integers(0, 4)) == 0:                      # some good lines among the junk
        parts.insert(draw(st.integers(0, len(parts))), b"\n" + GOOD_LINE.encode() + b"\r\n")
    return b"".join(parts)


def _check_line(raw: bytes) -> None:
    """Each line of ``raw`` through both formats: a sample or a LineError of a known kind."""
    for line in raw.split(b"\n"):
        text = line.rstrip(b"\r").decode("ascii", errors="replace")
        for pattern, units in ((PATTERN, "deg"), (VENDOR, "mrad")):
            try:
                parse_line(text, pattern, units=units, range_deg=30.0)
            except LineError as exc:
                assert exc.kind in ("garbled", "checksum", "range")


@settings(HOSTILE, max_examples=700)
@given(cx1_lines())
def test_cx1_bytes_are_samples_or_counted_line_errors(raw):
    _check_line(raw)
    context = SensorContext(section="tilt")
    plugin = CX1Tilt(CX1Tilt.Config(port="loop://"), context)
    stamps, rows = [], []
    plugin._take(b"\n" + raw + b"\n", 1_000_000, stamps, rows)  # a leading newline: synced
    plugin._take(raw, 2_000_000, stamps, rows)                  # and again without a line end
    assert len(plugin._buffer) <= MAX_LINE_BYTES
    lines = [x for x in raw.split(b"\n") if x.rstrip(b"\r").decode("ascii", "replace").strip()]
    assert len(rows) + sum(context.counters.values()) >= len(lines)
    OUTCOMES["cx1 line", "works" if rows else "line error"] += 1


def test_endless_cx1_line_over_a_pty_is_one_counted_fault_and_memory_stays_bounded():
    transport = PtyTransport()
    context = SensorContext(section="tilt")
    try:
        with CX1Tilt(CX1Tilt.Config(port=transport.url), context) as plugin:
            plugin.read(0.1)
            sent, biggest = 0, 0
            junk = b"7" * 1024
            while sent < 100_000:                        # 100 kB without a newline
                try:
                    sent += os.write(transport.master, junk)
                except BlockingIOError:
                    pass
                plugin.read(0.002)
                biggest = max(biggest, len(plugin._buffer))
            for _ in range(40):
                plugin.read(0.02)
                biggest = max(biggest, len(plugin._buffer))
            transport.send(b"\r\n" + sentence(0.5, 0.25, 21.0).encode())
            got = []
            for _ in range(50):
                got.append(plugin.read(0.05))
                if sum(len(b) for b in got) and not plugin._buffer:
                    break
    finally:
        transport.close()
    assert biggest <= MAX_LINE_BYTES + 4096, biggest
    assert context.counters == {"garbled": 1}, context.counters
    values = np.concatenate([b.values["tilt_x_deg"] for b in got])
    np.testing.assert_allclose(values, [0.5])                     # the next good line is kept


def test_a_long_complete_line_is_a_fault_not_parsed():
    context = SensorContext(section="tilt")
    plugin = CX1Tilt(CX1Tilt.Config(port="loop://"), context)
    stamps, rows = [], []
    long_line = b"$CX1," + b"1" * 100_000 + b"\r\n"
    plugin._take(b"\n" + long_line + sentence(0.1, 0.2, 20.0).encode(), 1_000_000, stamps, rows)
    assert context.counters == {"garbled": 1} and len(rows) == 1


# ---- the count -------------------------------------------------------------------------------

def test_generated_inputs_total_at_least_2000(capsys):
    """Runs last in file order: the hypothesis tests above have counted their inputs."""
    total = sum(OUTCOMES.values())
    if total == 0:
        pytest.skip("run with the hypothesis tests of this file to count their inputs")
    with capsys.disabled():
        print(f"\nhostile inputs: {total} ({dict(sorted(OUTCOMES.items()))})")
    assert total >= MIN_INPUTS
