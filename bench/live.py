"""``run --live``: every running trial streamed to one Rerun viewer as it happens (issue 25, point 4).

The run's process starts one viewer (``bench.viewer.start_live_viewer``): the native viewer where
one can start (``bench.viewer.has_display`` and it stays up), else ``rerun --serve-web`` on
127.0.0.1, whose URL the run prints once. Each trial, in whatever worker process, streams to that
viewer's gRPC port (:class:`LiveStream`, an episode observer): its own recording (the trial's recording id, so the
viewer lists one recording per trial), the same blueprint and entities as its ``.rrd``, sent by the
same code (``bench.recorder.Recorder.window`` / ``send_rows``). The ``.rrd`` files are written as
without ``--live`` (the live stream only reads the recorder's buffers).

No viewer can stall or fail a trial:

* The trial's thread never calls the Rerun SDK for the live stream. Every ``interval_s`` it cuts a
  window of the recorder's rows (list slices) and leaves it in a one-slot mailbox; a daemon thread
  of its own (the *pump*) sends it and then waits for the viewer to take it (``flush`` with
  ``FLUSH_TIMEOUT_S``). While the pump is busy, the next window replaces the waiting one and covers
  its rows too (so at most one window waits and one is in flight: the SDK's own queue, 100
  messages with blocking back-pressure, never grows without bound and never blocks the trial).
* A viewer that is killed makes the flush fail at once, one that is stopped or too slow makes it
  time out; either way the pump gives up on the stream (one line on stderr) and this process
  streams no more trials to that viewer (``_FAILED``). A window left waiting for ``STALL_S`` (a pump
  stuck inside the SDK) gives up the same way, from the trial's side.
* At the trial's end the last window is offered and the trial waits at most ``CLOSE_WAIT_S`` for the
  pump to send it and close its gRPC client (which sends what the client still holds), else gives
  up on the stream as above; a pump stuck in the SDK (a send or ``disconnect`` waiting on a stopped
  viewer) is left behind as a daemon thread, ended when the viewer is stopped at the end of the run
  or the worker exits. So a stopped viewer costs each worker at most
  ``CLOSE_WAIT_S`` at one trial's end, and then nothing.
* The viewer's side is bounded by rerun itself: the web server's proxy keeps at most
  ``--server-memory-limit`` (rerun's default, 1 GiB) for late-joining browsers, the native viewer
  its ``--memory-limit`` (75 % of RAM); both drop the oldest data first.
"""

from __future__ import annotations

import sys
import threading
import time
from pathlib import Path
from typing import Any

from explore.records import DecisionRecord, EpisodeStart, EpisodeSummary, StepRecord

#: A window of the trial's rows at most this often (wall seconds).
INTERVAL_S = 0.5
#: How long the pump waits for the viewer to take one window before it gives up on the stream.
FLUSH_TIMEOUT_S = 10.0
#: How long a window may wait for a pump stuck inside the SDK before the trial gives up on the stream.
STALL_S = 15.0
#: How long a trial's end waits for its last window to reach the viewer before it gives up on the stream.
CLOSE_WAIT_S = 5.0

#: The viewers (SDK URLs) this process gave up on: later trials here do not try them again.
_FAILED: set[str] = set()


class LiveStream:
    """Episode observer streaming one trial to the viewer at ``url`` (see the module's doc).

    ``recorder``: the trial's file recorder (``bench.recorder.Recorder``, placed before this one
    among the observers), whose buffers the windows are cut from; None (``--no-record``): a
    recorder of this stream's own buffers the trial, and is never written."""

    def __init__(self, url: str, recorder: Any | None, *, recording_id: str = "", recording_name: str = "",
                 properties: dict[str, dict[str, Any]] | None = None, interval_s: float = INTERVAL_S) -> None:
        from bench.recorder import Recorder

        self.url = url
        self.own = recorder is None
        if recorder is None:
            recorder = Recorder(Path("unwritten.rrd"), recording_id=recording_id, recording_name=recording_name,
                                properties=properties)
            recorder.closed = True  # a buffer only: its on_end writes nothing
        self.recorder = recorder
        self.interval_s = interval_s
        self.cond = threading.Condition()
        self.pending: tuple[Any, bool] | None = None  # (window, last) waiting for the pump
        self.pending_since = 0.0
        self.mark: tuple[int, ...] | None = None  # the rows up to here were handed over
        self.pending_mark: tuple[int, ...] | None = None  # where the waiting window begins
        self.last_offer = -float("inf")
        self.error: str | None = None  # why this stream was given up
        self.windows_sent = 0
        self.done = threading.Event()
        self.thread: threading.Thread | None = None

    @property
    def alive(self) -> bool:
        return self.thread is not None and self.error is None

    # -- observer (the trial's thread) -----------------------------------------------------------
    def on_start(self, start: EpisodeStart) -> None:
        if self.own:
            self.recorder.on_start(start)
        if self.url in _FAILED:
            self.done.set()
            return
        self.thread = threading.Thread(target=self._pump, name="explore-bench-live", daemon=True)
        self.thread.start()

    def on_step(self, record: StepRecord) -> None:
        if self.own:
            self.recorder.on_step(record)
        if self.alive and time.monotonic() - self.last_offer >= self.interval_s:
            self._offer(last=False)

    def on_decision(self, record: DecisionRecord) -> None:
        if self.own:
            self.recorder.on_decision(record)

    def on_end(self, summary: EpisodeSummary) -> None:
        if self.own:
            self.recorder.on_end(summary)
        self.finish()

    def finish(self) -> None:
        """Offer the last window and wait at most ``CLOSE_WAIT_S`` for it to reach the viewer (also
        after a trial that failed: its recorder's ERROR line goes out)."""
        if not self.alive:
            return
        self._offer(last=True)
        if self.error is None and not self.done.wait(CLOSE_WAIT_S):  # the pump is stuck in the SDK
            with self.cond:
                self._give_up(f"the viewer took no data for {CLOSE_WAIT_S:g} s at the trial's end")

    def _offer(self, last: bool) -> None:
        now = time.monotonic()
        self.last_offer = now
        with self.cond:
            if self.pending is not None:  # the pump has not taken the previous window: this one covers it
                if now - self.pending_since > STALL_S:
                    self._give_up(f"the viewer took no data for {STALL_S:g} s")
                    return
                start = self.pending_mark
            else:
                start, self.pending_since = self.mark, now
            window, self.mark = self.recorder.window(start)
            self.pending, self.pending_mark = (window, last), start
            self.cond.notify()

    def _give_up(self, why: str) -> None:
        """Stop streaming (called with ``cond`` held or from the pump)."""
        if self.error is None:
            self.error = why
            _FAILED.add(self.url)
            self.pending = None
            print(f"live: {self.recorder.recording_name}: {why}; this worker streams no more trials to the "
                  "viewer (the recordings are written as usual)", file=sys.stderr, flush=True)
        self.cond.notify()

    # -- the pump (its own thread) ------------------------------------------------------------------
    def _take(self) -> tuple[Any, bool] | None:
        with self.cond:
            while self.pending is None and self.error is None:
                self.cond.wait()
            taken, self.pending = self.pending, None
            return taken

    def _pump(self) -> None:
        import rerun as rr

        from bench.errors import one_line
        from bench.recorder import APPLICATION_ID

        rec = None
        try:
            rec = rr.RecordingStream(APPLICATION_ID, recording_id=self.recorder.recording_id)
            rec.set_sinks(rr.GrpcSink(self.url))
            while True:
                taken = self._take()
                if taken is None:
                    return
                window, last = taken
                if self.windows_sent == 0:
                    window.send_header(rec)
                window.send_rows(rec)
                if last and window.summary is not None:
                    window._send_properties(rec, None)  # the summary of the finished trial
                rec.flush(timeout_sec=FLUSH_TIMEOUT_S)
                self.windows_sent += 1
                if last:
                    # the flush hands the data to the gRPC client; closing the client sends what it
                    # still holds (bounded by the SDK's own timeout), and only then is the trial's
                    # end told that the stream is done (it waits at most CLOSE_WAIT_S for that)
                    rec.disconnect()
                    rec = None
                    return
        except Exception as exc:  # the viewer is gone, stopped or too slow: the trial goes on
            with self.cond:
                self._give_up(f"the live stream stopped ({one_line(exc)})")
        finally:
            self.done.set()
            if rec is not None:
                rec.disconnect()  # may wait on a stopped viewer: this daemon thread is left to it
