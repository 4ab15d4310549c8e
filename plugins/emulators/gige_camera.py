"""A GigE Vision camera on loopback: Aravis' fake camera serving the simulator's renders.

Run in its own process (one fake camera per address, UDP 3956)::

    python -m plugins.emulators.gige_camera --scenario table4-x --width 2592 --height 2048 \
        [--color bayer_rg] [--lost-ratio R] [--fps F] [--truth truth.jsonl]

The client side is real: GVCP register access and GVSP streaming through Aravis' fake camera.
Frames are pre-rendered at start-up into a small ring (rendering takes ~0.3–1 s a frame) and
copied into each outgoing buffer by a fill callback registered through ctypes (PyGObject frees
a Python callback passed to ``set_fill_pattern`` and crashes on the first frame). Renders are
8-bit unless ``--bit-depth 16``, which gives Mono12/Mono16 their own low bits.

A mono camera (the default) offers Mono8, Mono12 and Mono16; ``--color bayer_rg`` (or
``bayer_gr``, ``bayer_gb``, ``bayer_bg``) makes it a colour camera offering the 8- and 12-bit
Bayer formats of that pattern (BayerRG8, BayerRG12), serving the simulator's mosaics, with ROI
offsets in steps of 2 like a real colour camera.

Like a real camera, timestamps count from the camera's power-up on its own oscillator
(``--drift-ppm``), not the host's clock. A frame is stamped when its pixels are in the buffer,
just before it is sent; ``--readout-us`` models a real camera's exposure-to-send latency.
Every served frame is written to the ``--truth`` log (JSON lines): camera and host timestamps,
which scenario capture and frame it was, the ROI, pixel format, exposure and gain the camera
was set to. A capture advances at every
AcquisitionStart, so each burst of the acquisition engine gets the next scenario capture.
"""

from __future__ import annotations

import argparse
import ctypes
import json
import re
import signal
import socket
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.core import COLOR_FILTERS, relay_signals

GVCP_PORT = 3956
REG_WIDTH = 0x100
REG_HEIGHT = 0x104
REG_SENSOR_HEIGHT = 0x118
REG_SENSOR_WIDTH = 0x11C
REG_ACQUISITION = 0x124
REG_PIXEL_FORMAT = 0x128
REG_OFFSET_X = 0x130
REG_OFFSET_Y = 0x134
REG_FRAME_PERIOD_US = 0x138

PFNC = {                            # GenICam PFNC codes (Aravis' ARV_PIXEL_FORMAT_*)
    "Mono8": 0x01080001, "Mono12": 0x01100005, "Mono16": 0x01100007,
    "BayerGR8": 0x01080008, "BayerRG8": 0x01080009, "BayerGB8": 0x0108000A, "BayerBG8": 0x0108000B,
    "BayerGR12": 0x01100010, "BayerRG12": 0x01100011, "BayerGB12": 0x01100012,
    "BayerBG12": 0x01100013,
}
PIXEL_FORMAT_NAMES = {v: k for k, v in PFNC.items()}
ACQUISITION_SEEN = 2   # written over AcquisitionStart's 1: streaming goes on (it tests != 0)

FillPattern = ctypes.CFUNCTYPE(
    None, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_uint32, ctypes.c_uint32, ctypes.c_uint32
)


def load_libaravis() -> ctypes.CDLL:
    """libaravis through ctypes, with the signatures of the few buffer calls the callback needs."""
    lib = ctypes.CDLL("libaravis-0.8.so.0")
    lib.arv_buffer_get_data.restype = ctypes.c_void_p
    lib.arv_buffer_get_data.argtypes = [ctypes.c_void_p, ctypes.POINTER(ctypes.c_size_t)]
    for name in ("arv_buffer_get_timestamp", "arv_buffer_get_frame_id"):
        getattr(lib, name).restype = ctypes.c_uint64
        getattr(lib, name).argtypes = [ctypes.c_void_p]
    for name in ("arv_buffer_get_image_width", "arv_buffer_get_image_height"):
        getattr(lib, name).restype = ctypes.c_int
        getattr(lib, name).argtypes = [ctypes.c_void_p]
    lib.arv_buffer_set_timestamp.restype = None
    lib.arv_buffer_set_timestamp.argtypes = [ctypes.c_void_p, ctypes.c_uint64]
    lib.arv_fake_camera_set_fill_pattern.restype = None
    lib.arv_fake_camera_set_fill_pattern.argtypes = [ctypes.c_void_p, FillPattern, ctypes.c_void_p]
    return lib


def test_pattern(index: int, height: int, width: int) -> np.ndarray:
    """A moving diagonal ramp with the frame index in it: every frame and pixel is checkable."""
    y, x = np.mgrid[0:height, 0:width]
    return ((x + 2 * y + 7 * index) % 251).astype(np.uint8)


def color_test_pattern(index: int, height: int, width: int) -> np.ndarray:
    """The ramp in colour (H, W, 3): R, G and B differ at every pixel (a misread pattern shows)."""
    ramp = test_pattern(index, height, width).astype(np.uint16)
    return np.stack([(ramp + shift) % 251 for shift in (0, 80, 160)], axis=-1).astype(np.uint8)


def sample_cfa(rgb: np.ndarray, pattern: str) -> np.ndarray:
    """The Bayer mosaic (H, W) of an (H, W, 3) image: each pixel keeps its filter's channel.

    ``pattern`` names the filters of the 2×2 cell from the top-left pixel, row by row ("RGGB").
    """
    out = np.empty(rgb.shape[:2], rgb.dtype)
    for k, channel in enumerate(pattern):
        dy, dx = divmod(k, 2)
        out[dy::2, dx::2] = rgb[dy::2, dx::2, "RGB".index(channel)]
    return out


def pixel_formats(color: str) -> list[str]:
    """What the camera offers: Mono8/12/16, or the 8- and 12-bit Bayer formats of its pattern."""
    pattern = COLOR_FILTERS[color]
    if pattern is None:
        return ["Mono8", "Mono12", "Mono16"]
    return [f"Bayer{pattern[:2]}8", f"Bayer{pattern[:2]}12"]


def bits_of(pixel_format: str) -> int:
    """Bits a pixel of ``pixel_format`` carries (Mono12 → 12, BayerRG8 → 8)."""
    return int(re.search(r"\d+$", pixel_format).group())


def to_pixel_format(image: np.ndarray, pixel_format: str) -> np.ndarray:
    """An 8- or 16-bit render as the camera sends it: *8 in uint8, *12 and Mono16 in uint16."""
    if pixel_format not in PFNC:
        raise ValueError(f"unsupported pixel format {pixel_format!r}")
    bits = bits_of(pixel_format)
    if image.dtype == np.uint16:
        out = image >> np.uint16(16 - bits)
        return out.astype(np.uint8) if bits == 8 else out.astype("<u2")
    if bits == 8:
        return image
    if bits == 12:
        return (image.astype("<u2") << 4) | (image.astype("<u2") >> 4)
    return image.astype("<u2") * np.uint16(257)


def crop_roi(image: np.ndarray, x: int, y: int, width: int, height: int) -> np.ndarray:
    """The sensor region the camera is set to, zero-filled where it runs past the sensor."""
    out = np.zeros((height, width), dtype=image.dtype)
    part = image[y:y + height, x:x + width]
    out[:part.shape[0], :part.shape[1]] = part
    return out


@dataclass(frozen=True)
class CameraClock:
    """The camera's timestamp counter: ns since power-up on an oscillator off by ``drift_ppm``."""

    boot_ns: int
    drift_ppm: float = 0.0

    def camera_ns(self, host_ns: int) -> int:
        return round((host_ns - self.boot_ns) * (1.0 + self.drift_ppm * 1e-6))


def pattern_frame(index: int, height: int, width: int, bit_depth: int = 8,
                  color: str = "mono") -> np.ndarray:
    """Test-pattern frame ``index`` as the sensor sees it: the ramp, or its colour's mosaic."""
    pattern = COLOR_FILTERS[color]
    image = (test_pattern(index, height, width) if pattern is None
             else sample_cfa(color_test_pattern(index, height, width), pattern))
    return image.astype(np.uint16) * np.uint16(257) if bit_depth == 16 else image


def render_ring(scenario: str, width: int, height: int, captures: int, frames: int,
                seed: int, noise: str | None, cache: Path | None,
                bit_depth: int = 8, color: str = "mono") -> dict[tuple[int, int], np.ndarray]:
    """Full-sensor frames (uint8, or uint16 at ``bit_depth`` 16) keyed by (capture, frame).

    A colour camera's frames are Bayer mosaics of its ``color`` pattern (the simulator renders
    them with ``make_scenario(..., color=...)``).
    """
    if scenario == "pattern":
        return {(c, f): pattern_frame(c * frames + f, height, width, bit_depth, color)
                for c in range(captures) for f in range(frames)}
    from pipeline.simulation import make_scenario

    kwargs = {"captures": captures, "frames_per_capture": frames, "seed": seed}
    if noise is not None:
        kwargs["noise"] = noise
    if color != "mono":
        kwargs["color"] = color
    try:
        scene = make_scenario(scenario, **kwargs)
    except TypeError as exc:
        if "color" not in str(exc):
            raise
        raise SystemExit(f"gige emulator: this simulator cannot render colour ({exc}); "
                         "use --scenario pattern") from None
    tag = "" if color == "mono" else f"-{color}"
    ring = {}
    for c in range(captures):
        for f in range(frames):
            key = (f"{scenario}-{noise or 'default'}-s{seed}-n{captures}x{frames}-c{c}-f{f}"
                   f"-{bit_depth}bit{tag}")
            path = cache / f"{key}.npy" if cache else None
            if path is not None and path.exists():
                image = np.load(path)
            else:
                image = np.asarray(scene.render(c, f, bit_depth=bit_depth))
                if path is not None:
                    path.parent.mkdir(parents=True, exist_ok=True)
                    np.save(path, image)
            ring[(c, f)] = fit_to_sensor(image, width, height, color)
    return ring


def fit_to_sensor(image: np.ndarray, width: int, height: int, color: str = "mono") -> np.ndarray:
    """A render of another size resized to the sensor (the scenario's intrinsics no longer hold).

    A mosaic cannot be resized (it would mix its colours): a colour render must fit as it is.
    """
    if image.shape == (height, width):
        return image
    if color != "mono":
        raise SystemExit(f"gige emulator: the {color} render is {image.shape[1]}x{image.shape[0]}, "
                         f"not {width}x{height}; a mosaic is not resized: give the scenario's size")
    import cv2

    print(f"gige emulator: render {image.shape[1]}x{image.shape[0]} resized to {width}x{height}; "
          "the scenario's intrinsics do not apply", file=sys.stderr)
    return cv2.resize(image, (width, height), interpolation=cv2.INTER_AREA)


def genicam_for(xml: str, color: str = "mono") -> str:
    """The fake camera's GenICam XML as a mono or a ``color`` camera: its formats, its ROI steps.

    The stock XML offers Mono8, Mono16, RGB8 and all four Bayer8 orders at once; a real camera
    offers one family (:func:`pixel_formats`), and a colour one steps its ROI offsets by 2 so
    that the region keeps the sensor's pattern.
    """
    head = re.search(r'<Enumeration Name="PixelFormat"[^>]*>\s*<DisplayName>[^<]*</DisplayName>\s*',
                     xml)
    tail = xml.find("<pValue>PixelFormatRegister</pValue>", head.end() if head else 0)
    if head is None or tail < 0:
        raise RuntimeError("unexpected fake camera GenICam XML: no PixelFormat enumeration")
    entries = "".join(f'<EnumEntry Name="{name}" NameSpace="Standard">\n\t\t\t<Value>{PFNC[name]}'
                      f'</Value>\n\t\t</EnumEntry>\n\t\t' for name in pixel_formats(color))
    xml = xml[:head.end()] + entries + xml[tail:]
    if COLOR_FILTERS[color] is not None:
        for name in ("OffsetX", "OffsetY"):
            xml, found = re.subn(rf'(<Integer Name="{name}"(?:(?!</Integer>).)*<Inc>)1(</Inc>)',
                                 r"\g<1>2\2", xml, count=1, flags=re.DOTALL)
            if not found:
                raise RuntimeError(f"unexpected fake camera GenICam XML: no {name} increment")
    return xml


def check_port_free(address: str) -> None:
    """Fail early when another camera holds GVCP on ``address`` (Aravis would report running)."""
    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        probe.bind((address, GVCP_PORT))
    except OSError as exc:
        raise SystemExit(f"gige emulator: {address}:{GVCP_PORT} is in use ({exc.strerror}); "
                         "another GigE camera or emulator is running there") from None
    finally:
        probe.close()


class EmulatedCamera:
    """An Aravis GvFakeCamera whose fill callback copies the ring's frames into each buffer."""

    def __init__(self, ring: dict[tuple[int, int], np.ndarray], *, interface: str = "lo",
                 serial: str = "HIVBDM-EMU", fps: float = 22.0, lost_ratio: float = 0.0,
                 drift_ppm: float = 20.0, readout_us: float = 0.0, boot_ns: int | None = None,
                 truth: Path | None = None, meta: dict | None = None, color: str = "mono"):
        import gi

        gi.require_version("Aravis", "0.8")
        from gi.repository import Aravis

        self.ring = ring
        self.captures = 1 + max(c for c, _ in ring)
        self.frames = 1 + max(f for _, f in ring)
        height, width = next(iter(ring.values())).shape
        self.clock = CameraClock(time.time_ns() if boot_ns is None else boot_ns, drift_ppm)
        self.lib = load_libaravis()
        self._xml_dir = tempfile.TemporaryDirectory(prefix="hivbdm-gige-")
        xml_path = Path(self._xml_dir.name) / "hivbdm-fake-camera.xml"
        stock_xml = Aravis.FakeCamera.new(serial).get_genicam_xml()[0]
        xml_path.write_text(genicam_for(stock_xml, color))
        self.gv = Aravis.GvFakeCamera.new_full(interface, serial, str(xml_path))
        self.gv.set_property("gvsp-lost-ratio", float(lost_ratio))
        self.fake = self.gv.get_fake_camera()
        for reg, value in ((REG_SENSOR_WIDTH, width), (REG_SENSOR_HEIGHT, height),
                           (REG_WIDTH, width), (REG_HEIGHT, height),
                           (REG_FRAME_PERIOD_US, round(1e6 / fps)),
                           (REG_PIXEL_FORMAT, PFNC[pixel_formats(color)[0]])):
            self.fake.write_register(reg, value)
        self.readout_ns = round(readout_us * 1e3)
        self.served = 0
        self.callback_errors = 0
        self._burst = -1
        self._frame_in_burst = 0
        self._converted: dict[tuple[int, int], np.ndarray] = {}
        self._setting: tuple | None = None
        # kept open for the camera's life, closed in close()
        self._truth = open(truth, "a", buffering=1) if truth else None  # noqa: SIM115
        self._callback = FillPattern(self._fill)       # kept alive as long as the camera
        self.lib.arv_fake_camera_set_fill_pattern(hash(self.fake), self._callback, None)
        self.log({"event": "start", "width": width, "height": height, "fps": fps, "color": color,
                  "pixel_formats": pixel_formats(color),
                  "lost_ratio": lost_ratio, "drift_ppm": drift_ppm, "readout_us": readout_us,
                  "captures": self.captures,
                  "frames_per_capture": self.frames, "boot_ns": self.clock.boot_ns,
                  "running": bool(self.gv.is_running()), **(meta or {})})

    def log(self, record: dict) -> None:
        """One JSON line on the truth log."""
        if self._truth is not None:
            self._truth.write(json.dumps(record) + "\n")

    def _register(self, address: int) -> int:
        return int(self.fake.read_register(address)[1])

    def _image(self, capture: int, frame: int, pixel_format: str,
               roi: tuple[int, int, int, int]) -> np.ndarray:
        """The frame as sent for this format and ROI, cached so a fill is one memmove."""
        setting = (pixel_format, roi)
        if setting != self._setting:
            self._setting = setting
            self._converted.clear()
        key = (capture, frame)
        if key not in self._converted:
            full = to_pixel_format(self.ring[key], pixel_format)
            self._converted[key] = np.ascontiguousarray(crop_roi(full, *roi))
        return self._converted[key]

    def _fill(self, buffer, _user_data, exposure_us, gain, pixel_format) -> None:
        """Fake camera thread: copy the next scenario frame into ``buffer`` and log its truth."""
        try:
            self._fill_buffer(buffer, int(exposure_us), int(gain), int(pixel_format))
        except Exception as exc:  # noqa: BLE001 - an exception must not unwind into C
            self.callback_errors += 1
            print(f"gige emulator: fill callback failed: {exc!r}", file=sys.stderr)

    def _fill_buffer(self, buffer, exposure_us: int, gain: int, pixel_format: int) -> None:
        if self._register(REG_ACQUISITION) != ACQUISITION_SEEN:   # a new AcquisitionStart
            self.fake.write_register(REG_ACQUISITION, ACQUISITION_SEEN)
            self._burst += 1
            self._frame_in_burst = 0
        capture = self._burst % self.captures
        frame = self._frame_in_burst % self.frames
        self._frame_in_burst += 1
        lib = self.lib
        width = lib.arv_buffer_get_image_width(buffer)
        height = lib.arv_buffer_get_image_height(buffer)
        x, y = self._register(REG_OFFSET_X), self._register(REG_OFFSET_Y)
        name = PIXEL_FORMAT_NAMES.get(pixel_format)
        if name is not None:
            roi = self._image(capture, frame, name, (x, y, width, height))
            ctypes.memmove(lib.arv_buffer_get_data(buffer, None), roi.ctypes.data, roi.nbytes)
        # Stamp once the pixels are in place: the copy is the emulator's overhead, not the
        # camera's; a real camera's exposure-to-leader latency is modelled by readout_us.
        host_ns = time.time_ns() - self.readout_ns
        camera_ns = self.clock.camera_ns(host_ns)
        lib.arv_buffer_set_timestamp(buffer, camera_ns)
        self.served += 1
        self.log({"frame_id": lib.arv_buffer_get_frame_id(buffer), "camera_time_ns": camera_ns,
                  "host_time_ns": host_ns, "burst": self._burst, "capture": capture,
                  "frame": frame, "x": x, "y": y, "width": width, "height": height,
                  "pixel_format": name or hex(pixel_format), "exposure_us": exposure_us,
                  "gain": gain})

    def close(self) -> None:
        """Stop serving; the GVCP/GVSP sockets close with the fake camera object."""
        self.log({"event": "stop", "served": self.served, "callback_errors": self.callback_errors})
        self.lib.arv_fake_camera_set_fill_pattern(hash(self.fake), FillPattern(), None)
        self.fake = None
        self.gv = None
        if self._truth is not None:
            self._truth.close()
            self._truth = None
        self._xml_dir.cleanup()


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="python -m plugins.emulators.gige_camera",
                                     description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", default="pattern",
                        help="simulator scenario (e.g. table4-x), or 'pattern' for a test ramp")
    parser.add_argument("--width", type=int, default=2592)
    parser.add_argument("--height", type=int, default=2048)
    parser.add_argument("--fps", type=float, default=22.0,
                        help="frame rate until the client sets one")
    parser.add_argument("--lost-ratio", type=float, default=0.0,
                        help="fraction of GVSP packets dropped")
    parser.add_argument("--drift-ppm", type=float, default=20.0,
                        help="camera oscillator error: camera time runs fast by this many ppm")
    parser.add_argument("--readout-us", type=float, default=0.0,
                        help="modelled exposure-to-send latency: stamps are this much earlier")
    parser.add_argument("--boot-ns", type=int, default=None,
                        help="host time (ns) the camera clock counts from: give the first run's "
                             "to resume after a network outage (default: now, a power-up)")
    parser.add_argument("--color", choices=tuple(COLOR_FILTERS), default="mono",
                        help="mono, or a colour camera's Bayer pattern: it then offers "
                             "BayerRG8/BayerRG12 (for bayer_rg) and serves mosaics")
    parser.add_argument("--bit-depth", type=int, choices=(8, 16), default=8,
                        help="render depth: 16 gives Mono12/Mono16 their own low bits")
    parser.add_argument("--captures", type=int, default=1, help="scenario captures in the ring")
    parser.add_argument("--frames-per-capture", type=int, default=10)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--noise", default=None, help="simulator noise profile")
    parser.add_argument("--cache", type=Path, default=None, help="folder caching renders as .npy")
    parser.add_argument("--interface", default="lo")
    parser.add_argument("--address", default="127.0.0.1",
                        help="the interface's IPv4 address (checked free before starting)")
    parser.add_argument("--serial", default="HIVBDM-EMU")
    parser.add_argument("--truth", type=Path, default=None, help="JSON-lines log of served frames")
    return parser.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    check_port_free(args.address)
    started = time.monotonic()
    ring = render_ring(args.scenario, args.width, args.height, args.captures,
                       args.frames_per_capture, args.seed, args.noise, args.cache,
                       args.bit_depth, args.color)
    render_s = time.monotonic() - started
    camera = EmulatedCamera(ring, interface=args.interface, serial=args.serial, fps=args.fps,
                            lost_ratio=args.lost_ratio, drift_ppm=args.drift_ppm,
                            readout_us=args.readout_us, boot_ns=args.boot_ns, truth=args.truth,
                            color=args.color,
                            meta={"scenario": args.scenario, "bit_depth": args.bit_depth,
                                  "render_s": round(render_s, 3)})
    stop = threading.Event()
    with relay_signals({signal.SIGTERM: stop.set, signal.SIGINT: stop.set}):
        print(json.dumps({"event": "ready", "address": args.address, "serial": args.serial,
                          "width": args.width, "height": args.height, "color": args.color,
                          "render_s": round(render_s, 3)}), flush=True)
        try:
            while not stop.wait(0.2):
                pass
        finally:
            camera.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
