"""Acquisition engine: camera bursts on a schedule, series sensors logged continuously, one clock.

Every sample is stamped on the host clock (``plugins.base.host_time_us``). Each series sensor
runs in its own thread and appends to ``raw/<section>`` in batches (each append commits).
Camera frames go through a bounded queue to a writer thread (frames waiting are appended in
one commit): when the queue is full a frame is dropped and counted, memory never grows. When
bursts run back to back or the schedule's gap is under ``CONTINUOUS_GAP_S``, a camera with a
``stream(fps)`` method keeps streaming and the engine cuts the stream into captures, handing
frames to the writer one by one (no stop/start between bursts); otherwise each burst starts
and stops the camera (one AcquisitionStart per capture, as the emulator rig expects). Camera
timestamps are mapped to host time by an offset and drift fitted over (camera time, host
arrival) pairs (``pipeline.acquisition._clock.fit_camera_clock``); the mapping is kept in ``raw/<camera>``
attrs. Faults go to the store's event log. A stop
(``stop_event`` or Ctrl-C) finishes the current burst, flushes what arrived and commits it;
Ctrl-C only sets the stop, through ``pipeline.core._signals`` (a KeyboardInterrupt raised while a
thread holds a queue or store lock could leave the writer waiting on it, and an ``Event.set``
in the handler itself can deadlock); a second Ctrl-C raises KeyboardInterrupt as before.

``on_commit(CaptureCommitted)`` is called from the writer thread once every frame queued for
a capture is committed to the store (or lost and logged): ``hivbdm campaign serve`` passes a
callback emitting a Prefect event; this layer stays free of Prefect. A callback that raises is
logged, never raised. In continuous mode a frame held back for the clock check may be
committed after its capture's callback (it is then picked up by the next run).

The series threads live in ``pipeline.acquisition._series``, the run's report in
``pipeline.acquisition._report``, and plugins built from a campaign plus ``hivbdm acquire`` in
``pipeline.acquisition._command``.
"""

from __future__ import annotations

import collections
import queue
import signal
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from pipeline.acquisition._clock import fit_camera_clock, frame_times_us
from pipeline.acquisition._disk import MARGIN_BYTES, DiskGuard
from pipeline.acquisition._report import AcquisitionReport, SeriesStats
from pipeline.acquisition._series import SERIES_FLUSH_S, _SeriesThread
from pipeline.acquisition._wallclock import WallClock
from pipeline.core import FrameStatus, relay_signals
from plugins.base import CameraPlugin, Frame, SensorContext, SensorFault, SeriesPlugin, host_time_us

CLOCK_JUMP_US = 500_000        # a burst this far off the fit means a new camera clock
CLOCK_PAIRS_KEPT = 4000        # sliding window of the fit (≈ 3 days at 10 frames / 10 min)
BACK_TO_BACK_ABOVE_S = 60.0    # with `captures` given, longer schedules run bursts back to back
PROGRESS_EVERY_S = 30.0        # progress between bursts of a long schedule
SERIES_WARMUP_S = 3.0          # longest wait for the series sensors to open before a burst
SERIES_TAIL_S = 0.5            # series keep logging this long after the last burst
CONTINUOUS_GAP_S = 1.0        # a schedule gap below this keeps the camera streaming
CLOCK_JUMP_FRAMES = 3          # continuous mode: this many frames off the fit in a row = new clock
WRITE_BATCH = 8                # frames waiting in the queue appended (and committed) together
EVENT_QUEUE = 10_000           # events waiting for the disk; beyond this they are counted only


@dataclass(frozen=True)
class CaptureCommitted:
    """A capture whose frames are all committed: ``frames`` stored (flagged ones included),
    host times of its first and last stored frame (µs since the epoch, -1 if none stored)."""

    capture: int
    frames: int
    first_time_us: int
    last_time_us: int


class Acquisition:
    """The core loop over already-built plugins (built by ``acquire_command.run_acquisition``)."""

    def __init__(self, camera: CameraPlugin | None, series: dict[str, SeriesPlugin], store, *,
                 burst_frames: int, burst_fps: float, every_s: float,
                 captures: int | None = None, back_to_back: bool | None = None,
                 continuous: bool | None = None, camera_section: str = "camera",
                 frame_shape: tuple[int, int] | None = None,
                 queue_frames: int = 24, stop_event: threading.Event | None = None,
                 progress: Callable[[dict], None] | None = None,
                 clock_us: Callable[[], int] = host_time_us,
                 series_flush_s: float = SERIES_FLUSH_S,
                 on_commit: Callable[[CaptureCommitted], None] | None = None):
        self.camera, self.series, self.store = camera, dict(series), store
        self.burst_frames, self.burst_fps, self.every_s = burst_frames, burst_fps, every_s
        self.captures = captures
        back_to_back_given = bool(back_to_back)
        if back_to_back is None:
            back_to_back = captures is not None and every_s > BACK_TO_BACK_ABOVE_S
        self.back_to_back = back_to_back
        self.continuous = continuous_mode(camera, continuous, back_to_back_given, burst_frames,
                                          burst_fps, every_s)
        self.camera_section = camera_section
        self.frame_shape = frame_shape
        self.stop = stop_event or threading.Event()
        self.progress = progress
        self.clock_us = WallClock(clock_us, on_step=self._host_clock_stepped)
        self._host_step_us = 0                  # host clock steps not yet applied to the fit
        self.series_flush_s = series_flush_s
        self.on_commit = on_commit
        self._queued = 0                        # frames put on the queue (burst thread)
        self._written = 0                       # frames taken off it and appended (writer)
        self._closing: collections.deque = collections.deque()   # (capture, frames queued by then)
        self._committed: dict[int, list[int]] = {}   # capture → [frames, first µs, last µs]
        self.report = AcquisitionReport(series={name: SeriesStats() for name in self.series},
                                        continuous=self.continuous)
        self._suspect: list[tuple[int, int]] = []   # continuous: frames off the fit, in a row
        self._frames: queue.Queue = queue.Queue(maxsize=queue_frames)
        self._pairs: collections.deque = collections.deque(maxlen=CLOCK_PAIRS_KEPT)
        self._events: queue.Queue = queue.Queue(maxsize=EVENT_QUEUE)
        self._event_thread: threading.Thread | None = None
        self._dtype = None
        h, w = frame_shape or (2048, 2592)
        self.disk = DiskGuard(getattr(store, "path", ""), burst_frames * h * w * 2 + MARGIN_BYTES,
                              log=lambda kind, message: self._store_event("acquisition", kind,
                                                                          message))
        for name, plugin in self.series.items():
            self._wire(name, plugin)
        if camera is not None:
            self._wire(camera_section, camera)

    def _wire(self, section: str, plugin) -> None:
        """Give a plugin the engine's clock and fault sink (its counters are kept)."""
        if plugin.context is None:
            plugin.context = SensorContext(section=section)
        plugin.context.clock_us = self.clock_us
        plugin.context.fault = lambda kind, message, s=section: self.log(s, kind, message)

    def log(self, section: str, kind: str, message: str) -> None:
        """A fault or a drop: to the store's event log and the counts (never raises)."""
        if section == self.camera_section:
            faults = self.report.camera_faults
            faults[kind] = faults.get(kind, 0) + 1
        elif section in self.report.series:
            # plugin-reported faults (context.report) land here; thread-level ones in _fault
            stats = self.report.series[section]
            stats.faults[kind] = stats.faults.get(kind, 0) + 1
        self._store_event(section, kind, message)

    def _host_clock_stepped(self, step_us: int, wall_us: int) -> None:
        """WallClock: the host clock stepped (any thread). Stamps follow the host clock; the
        camera-clock fit's host side is shifted by the step (not taken for a camera reboot)."""
        import datetime as dt

        at = dt.datetime.fromtimestamp(wall_us / 1e6, dt.UTC).isoformat(timespec="seconds")
        self._host_step_us += step_us
        self._store_event("acquisition", "clock_step",
                          f"host clock stepped by {step_us / 1e6:+.3f} s at {at}; "
                          "stamps follow it, the schedule (monotonic) does not", time_us=wall_us)

    def _apply_host_step(self) -> None:
        """Burst thread: move the camera-clock pairs by the host steps seen since the last burst."""
        step, self._host_step_us = self._host_step_us, 0
        if step and self._pairs:
            pairs = [(c, h + step) for c, h in self._pairs]
            self._pairs.clear()
            self._pairs.extend(pairs)
            self._refit()

    def _store_event(self, section: str, kind: str, message: str,
                     time_us: int | None = None) -> None:
        """Queue an event for the event thread (a sensor thread never waits on the disk)."""
        event = (section, kind, message[:500], self.clock_us() if time_us is None else time_us)
        if self._event_thread is None:
            self._write_event(*event)
            return
        try:
            self._events.put_nowait(event)
        except queue.Full:
            self.report.events_dropped += 1

    def _write_event(self, section: str, kind: str, message: str, time_us: int) -> bool:
        """Append to the store's event log; a failure there is printed, never raised; False
        when the disk is full (the caller may hold the event and retry)."""
        try:
            self.store.log_event(section, kind, message, time_us=time_us)
            return True
        except Exception as exc:         # noqa: BLE001 - logging must not kill acquisition
            if self.disk.hit(exc):
                return False
            print(f"hivbdm acquire: cannot log event {section}/{kind}: {exc}", file=sys.stderr)
            return True

    def _event_writer(self) -> None:
        """Event thread: write queued events until the None sentinel; while the disk is full
        they are held (in order, at most ``EVENT_QUEUE``) and written once it has room."""
        held: collections.deque = collections.deque()
        done = False
        while not done:
            try:
                event = self._events.get(timeout=1.0 if held else None)
            except queue.Empty:
                event = ()
            done = event is None
            if event:
                if len(held) >= EVENT_QUEUE:
                    self.report.events_dropped += 1
                else:
                    held.append(event)
            while held and not self.disk.full.is_set():
                if not self._write_event(*held[0]):
                    break
                held.popleft()
        for section, kind, message, _ in held:
            print(f"hivbdm acquire: event not logged (disk full): {section}/{kind}: {message}",
                  file=sys.stderr)

    def run(self) -> AcquisitionReport:
        """Acquire until ``captures`` bursts are done or a stop; commit what arrived."""
        with relay_signals({signal.SIGINT: self._interrupt}, once=True):
            return self._run()

    def _interrupt(self) -> None:
        """Ctrl-C (from the signal relay thread): a stop like any other, marked as such."""
        self.report.interrupted = True
        self.stop.set()

    def _run(self) -> AcquisitionReport:
        start = time.monotonic()
        threads = [
            _SeriesThread(name, plugin, self.store, self.stop, self._store_event,
                          self.report.series[name], self.series_flush_s, disk=self.disk)
            for name, plugin in self.series.items()
        ]
        writer = threading.Thread(target=self._write_frames, name="frame-writer", daemon=True)
        self._event_thread = threading.Thread(target=self._event_writer, name="event-writer",
                                              daemon=True)
        self._event_thread.start()
        for t in threads:
            t.start()
        writer.start()
        try:
            warmup_end = time.monotonic() + SERIES_WARMUP_S
            for t in threads:
                t.ready.wait(max(0.0, warmup_end - time.monotonic()))
            self._bursts(time.monotonic())
            if self.captures is not None:
                self.stop.wait(SERIES_TAIL_S)
        except KeyboardInterrupt:
            self.report.interrupted = True
        finally:
            self.stop.set()
            for t in threads:
                t.join(timeout=30)
            self._frames.put(None)
            writer.join(timeout=120)
            if self.camera is not None:
                self.camera.close()
            self._store_clock()
            self._events.put(None)
            self._event_thread.join(timeout=60)
            self._event_thread = None
            if self.report.events_dropped:
                self._write_event(self.camera_section if self.camera else "acquire",
                                  "events_dropped", f"{self.report.events_dropped} events not "
                                  "logged (event queue full)", self.clock_us())
            self.report.duration_s = time.monotonic() - start
            self._notify()
        return self.report

    # ---- camera side -----------------------------------------------------------------------

    def _bursts(self, start: float) -> None:
        if self.camera is not None and self.continuous:
            self._stream_captures(start)
            return
        if self.camera is None:
            if self.captures is None:
                self._wait_until(float("inf"))
            else:
                self._wait_until(time.monotonic() + self.captures * max(self.every_s, 0.0))
            return
        capture = self._next_capture()
        opened = self._open_camera()
        done, due = 0, start
        while not self.stop.is_set() and (self.captures is None or done < self.captures):
            if not self.back_to_back and self._wait_until(due):
                break
            if not self.disk.space_back():          # paused on a full disk: skip this slot
                self.disk.count("slots")
                due = self._next_due(due)
                if self.back_to_back and self._wait_until(time.monotonic() + 1.0):
                    break
                continue
            if not opened:
                opened = self._open_camera()
            frames = self._grab() if opened else []
            if frames is None:
                opened = False
                frames = []
            self._enqueue(capture, frames)
            self._close_capture(capture)
            capture += 1
            done += 1
            self.report.captures = done
            self._notify()
            due = self._next_due(due)

    def _next_due(self, due: float) -> float:
        """The next slot on the monotonic schedule; an overrun is logged and restarts it now."""
        due += self.every_s
        if not self.back_to_back and due < time.monotonic():
            if self.every_s > 0:
                self.log(self.camera_section, "schedule",
                         f"burst overran its slot by {time.monotonic() - due:.1f} s")
            due = time.monotonic()
        return due

    def _stream_captures(self, start: float) -> None:
        """Continuous mode: one camera stream cut into captures of ``burst_frames`` frames."""
        capture = self._next_capture()
        opened = self._open_camera()
        frames = None
        done, due = 0, start
        period_s = 1.0 / self.burst_fps
        try:
            while not self.stop.is_set() and (self.captures is None or done < self.captures):
                if not self.disk.space_back():      # paused on a full disk: no stream
                    if frames is not None:
                        frames.close()
                        frames = None
                    self._release_held()
                    self.disk.count("slots")
                    if self._wait_until(due):
                        break
                    due += self.every_s
                    continue
                if not opened:
                    opened = self._open_camera()
                got = 0
                if opened:
                    if frames is None:
                        frames = self.camera.stream(self.burst_fps)
                    got, alive = self._stream_capture(frames, capture, due)
                    if not alive:
                        self._release_held()
                        frames, opened = None, False
                self._end_capture(capture, got)
                self._close_capture(capture)
                capture += 1
                done += 1
                self.report.captures = done
                self._notify()
                due += self.every_s
                if not self.back_to_back and due < time.monotonic() - period_s:
                    if self.every_s > 0:
                        self.log(self.camera_section, "schedule",
                                 f"capture overran its slot by {time.monotonic() - due:.1f} s")
                    due = time.monotonic()
        finally:
            if frames is not None:
                frames.close()                      # the plugin stops acquisition
            self._release_held()

    def _stream_capture(self, frames, capture: int, due: float) -> tuple[int, bool]:
        """Take one capture's frames off the stream: (frames taken, whether the stream lives)."""
        got = 0
        try:
            for frame in frames:
                if not self.back_to_back and time.monotonic() < due:
                    self.report.frames_between += 1     # in the schedule's gap: not a capture
                    continue
                self._take(capture, frame, refit=got + 1 == self.burst_frames)
                got += 1
                if got == self.burst_frames:
                    return got, True
        except SensorFault as exc:
            self.log(self.camera_section, exc.kind, exc.message)
        except Exception as exc:         # noqa: BLE001
            self.log(self.camera_section, "error", f"stream: {type(exc).__name__}: {exc}")
        self.camera.close()
        return got, False

    def _release_held(self) -> None:
        """Queue the frames held for the clock check, stamped by arrival (the stream ended)."""
        for c, f in self._suspect:
            self._queue_frame(c, f, f.time_us)
        self._suspect = []

    def _end_capture(self, capture: int, got: int) -> None:
        if got < self.burst_frames:
            self.log(self.camera_section, "short_burst",
                     f"capture {capture}: {got} of {self.burst_frames} frames")

    def _take(self, capture: int, frame: Frame, *, refit: bool) -> None:
        """Continuous mode: update the clock with one frame, stamp it, queue it (drop when full)."""
        if self._host_step_us:
            self._apply_host_step()
        clock = self.report.clock
        if frame.camera_time_us >= 0 and frame.image is not None \
                and frame.status == FrameStatus.OK:
            for item in self._clock_frame(capture, frame, refit):
                self._queue_frame(*item)
            return
        t_us = frame.time_us
        if frame.camera_time_us >= 0 and clock is not None and clock.valid:
            t_us = int(clock.to_host(frame.camera_time_us))
        self._queue_frame(capture, frame, t_us)

    def _clock_frame(self, capture: int, frame: Frame, refit: bool) -> list[tuple]:
        """(capture, frame, host µs) to queue once this whole frame's pair joined the fit.

        The fit is refitted when ``refit`` or while it has fewer pairs than a burst. A frame
        far off the fit is held back: ``CLOCK_JUMP_FRAMES`` in a row mean the camera clock
        jumped (a reboot), and the fit restarts from them; a frame back on the fit releases
        the held ones stamped with their arrival (outliers of the camera clock).
        """
        pair = (frame.camera_time_us, frame.time_us)
        clock = self.report.clock
        off_fit = clock is not None and clock.valid and bool(self._pairs) \
            and abs(int(clock.to_host(pair[0])) - pair[1]) > CLOCK_JUMP_US
        if off_fit:
            self._suspect.append((capture, frame))
            if len(self._suspect) < CLOCK_JUMP_FRAMES:
                return []
            held, self._suspect = self._suspect, []
            jump_us = float(np.median([clock.to_host(f.camera_time_us) - f.time_us
                                       for _, f in held]))
            self._pairs.clear()
            self.log(self.camera_section, "clock_reset",
                     f"capture {capture}: camera clock jumped by {jump_us / 1e6:+.3f} s; "
                     "refitting from these frames")
            self._pairs.extend((f.camera_time_us, f.time_us) for _, f in held)
            self._refit()
            return [(c, f, self._host_us(f)) for c, f in held]
        released = [(c, f, f.time_us) for c, f in self._suspect]
        self._suspect = []
        self._pairs.append(pair)
        if refit or len(self._pairs) <= self.burst_frames or clock is None or not clock.valid:
            self._refit()
        return released + [(capture, frame, self._host_us(frame))]

    def _host_us(self, frame: Frame) -> int:
        clock = self.report.clock
        return int(clock.to_host(frame.camera_time_us)) if clock.valid else frame.time_us

    def _refit(self) -> None:
        previous = self.report.clock
        cam, host = np.array(self._pairs, dtype=np.int64).T
        self.report.clock = fit_camera_clock(cam, host)
        if not self.report.clock.valid and (previous is None or previous.valid):
            self.log(self.camera_section, "clock",
                     f"camera timestamps not used: {self.report.clock.reason}")

    def _queue_frame(self, capture: int, f: Frame, t_us: int) -> None:
        if f.image is None or f.status != FrameStatus.OK:
            self.log(self.camera_section, "frame_failed",
                     f"capture {capture}: frame status {FrameStatus(f.status).name}")
        try:
            self._frames.put_nowait((capture, f, int(t_us)))
            self._queued += 1
        except queue.Full:
            self.report.frames_dropped += 1
            self.log(self.camera_section, "dropped",
                     f"capture {capture}: frame queue full (writer behind)")

    def _wait_until(self, t_monotonic: float) -> bool:
        """Wait for a stop or ``t_monotonic``, reporting progress meanwhile; True if stopped."""
        while (left := t_monotonic - time.monotonic()) > 0:
            if self.stop.wait(min(left, PROGRESS_EVERY_S)):
                return True
            if left > PROGRESS_EVERY_S:
                self._notify()
        return self.stop.is_set()

    def _next_capture(self) -> int:
        index = self.store.frame_index(self.camera_section)
        return int(index.capture.max()) + 1 if len(index) else 0

    def _open_camera(self) -> bool:
        try:
            self.camera.open()
            return True
        except SensorFault as exc:
            self.log(self.camera_section, exc.kind, exc.message)
        except Exception as exc:         # noqa: BLE001
            self.log(self.camera_section, "error", f"open: {type(exc).__name__}: {exc}")
        return False

    def _grab(self) -> list[Frame] | None:
        """One burst; None when the camera must be reopened."""
        try:
            return self.camera.grab_burst(self.burst_frames, self.burst_fps)
        except SensorFault as exc:
            self.log(self.camera_section, exc.kind, exc.message)
        except Exception as exc:         # noqa: BLE001
            self.log(self.camera_section, "error", f"grab: {type(exc).__name__}: {exc}")
        self.camera.close()
        return None

    def _enqueue(self, capture: int, frames: list[Frame]) -> None:
        """Refit the clock with this burst, stamp its frames, queue them (drop when full)."""
        self._apply_host_step()
        if len(frames) < self.burst_frames:
            self.log(self.camera_section, "short_burst",
                     f"capture {capture}: {len(frames)} of {self.burst_frames} frames")
        pairs = [(f.camera_time_us, f.time_us) for f in frames
                 if f.camera_time_us >= 0 and f.image is not None and f.status == FrameStatus.OK]
        clock = self.report.clock
        if pairs and clock is not None and clock.valid and self._pairs:
            cam, host = np.array(pairs, dtype=np.int64).T
            jump_us = float(np.median(clock.to_host(cam) - host))
            if abs(jump_us) > CLOCK_JUMP_US:      # the camera rebooted or was replaced
                self._pairs.clear()
                self.log(self.camera_section, "clock_reset",
                         f"capture {capture}: camera clock jumped by {jump_us / 1e6:+.3f} s; "
                         "refitting from this burst")
        self._pairs.extend(pairs)
        if self._pairs:
            self._refit()
        times = frame_times_us(frames, self.report.clock)
        for f, t in zip(frames, times):
            self._queue_frame(capture, f, int(t))

    def _write_frames(self) -> None:
        """Writer thread: frames waiting in the queue are appended together (one commit)."""
        done = False
        while not done:
            batch = [self._frames.get()]
            while batch[-1] is not None and len(batch) < WRITE_BATCH:
                try:
                    batch.append(self._frames.get_nowait())
                except queue.Empty:
                    break
            if batch[-1] is None:
                batch.pop()
                done = True
            rows = [row for row in map(self._row, batch) if row is not None]
            start = 0
            for end in range(1, len(rows) + 1):        # runs of one shape and dtype
                if end == len(rows) or rows[end][0].shape != rows[start][0].shape \
                        or rows[end][0].dtype != rows[start][0].dtype:
                    self._append(rows[start:end])
                    start = end
            self._written += len(batch)
            self._fire_commits(everything=done)

    def _close_capture(self, capture: int) -> None:
        """Burst thread: every frame of ``capture`` is queued (or dropped)."""
        if self.on_commit is not None:
            self._closing.append((capture, self._queued))

    def _fire_commits(self, everything: bool) -> None:
        """Writer thread: call ``on_commit`` for each closed capture whose frames are written."""
        while self._closing and (everything or self._closing[0][1] <= self._written):
            capture, _ = self._closing.popleft()
            frames, first_us, last_us = self._committed.pop(capture, (0, -1, -1))
            try:
                self.on_commit(CaptureCommitted(capture, frames, first_us, last_us))
            except Exception as exc:     # noqa: BLE001 - a callback must not stop the writer
                self._store_event(self.camera_section, "callback_failed",
                                  f"capture {capture}: on_commit: {type(exc).__name__}: {exc}")

    def _row(self, item) -> tuple | None:
        """(pixels, time_us, capture, status, camera_time_us) of a queued frame."""
        capture, frame, t_us = item
        image = frame.image
        if image is None or frame.status != FrameStatus.OK:
            image = self._blank(image)
            if image is None:
                self.log(self.camera_section, "write_failed",
                         f"capture {capture}: failed frame before any frame gave the size")
                return None
        elif self._dtype is None:
            self._dtype, self.frame_shape = image.dtype, image.shape
        return image, t_us, capture, int(frame.status), frame.camera_time_us

    def _append(self, rows: list[tuple]) -> None:
        """One committed append of frames of one shape; a failure is logged, not raised."""
        images, t_us, capture, status, camera_us = zip(*rows)
        try:
            self.store.append_frames(self.camera_section, np.stack(images), list(t_us),
                                     list(capture), list(status), camera_time_us=list(camera_us),
                                     color_filter=getattr(self.camera, "color_filter", None))
        except Exception as exc:         # noqa: BLE001 - a full disk must not hang the engine
            if self.disk.hit(exc):
                self.disk.count("frames", len(rows))
                return
            self.log(self.camera_section, "write_failed",
                     f"{len(rows)} frames lost: {type(exc).__name__}: {exc}")
            return
        self.report.frames_stored += len(rows)
        if self.on_commit is not None:
            for c, t in zip(capture, t_us):
                seen = self._committed.setdefault(int(c), [0, int(t), int(t)])
                seen[0] += 1
                seen[1], seen[2] = min(seen[1], int(t)), max(seen[2], int(t))
        self.report.frames_flagged += sum(s != FrameStatus.OK for s in status)

    def _blank(self, image) -> np.ndarray | None:
        """Pixels to store beside a flagged frame (never its partial data): zeros."""
        if self.frame_shape is None:
            return None
        return np.zeros(self.frame_shape, dtype=self._dtype or np.uint8)

    def _store_clock(self) -> None:
        clock = self.report.clock
        if clock is None or self.camera_section not in self.store.sections():
            return
        try:
            group = self.store._group(f"raw/{self.camera_section}", write=True)
            group.update_attributes({"clock_map": clock.attrs()})
        except Exception as exc:         # noqa: BLE001
            self.log(self.camera_section, "write_failed", f"clock map: {exc}")

    def _notify(self) -> None:
        if self.progress is not None:
            self.progress(self.snapshot())

    def snapshot(self) -> dict:
        """Progress: frames, rates and drops per sensor."""
        r = self.report
        return {
            "captures": r.captures, "frames_stored": r.frames_stored,
            "frames_dropped": r.frames_dropped, "frames_flagged": r.frames_flagged,
            "queued": self._frames.qsize(), "camera_faults": dict(r.camera_faults),
            "series": {n: {"samples": s.samples, "rate_hz": s.rate_hz, "faults": dict(s.faults)}
                       for n, s in r.series.items()},
        }


def continuous_mode(camera, asked: bool | None, back_to_back: bool, burst_frames: int,
                    burst_fps: float, every_s: float) -> bool:
    """Whether to keep the camera streaming: asked, else bursts back to back or a short gap.

    Only a camera with ``stream(fps)`` streams. ``back_to_back`` is what the caller asked for:
    the implicit back-to-back of a long schedule with ``captures`` given (a rehearsal or a link
    check) keeps one start/stop per capture.
    """
    if not callable(getattr(camera, "stream", None)):
        return False
    if asked is not None:
        return asked
    return back_to_back or every_s - burst_frames / burst_fps < CONTINUOUS_GAP_S
