"""What a fit is doing, on one updating line: tracing, compiling, solving, step k.

A `Display` is shown for the duration of a fit (`showing`); the drivers announce their
phases with `phase`, and a solve compiled with per-step reporting (`fit(progress=
"steps")`) calls `step` from inside the compiled loop through `jax.debug.callback`. That
callback runs on the XLA runtime's thread, where no context variable of the caller is
visible, so the display being shown is looked up in this module at run time (one fit at
a time per process shows one). Programs with a host callback are not written to JAX's
persistent compilation cache, so per-step reporting is an opt-in; phases cost nothing.

On a terminal the line is rewritten in place and cleared at the end; elsewhere (a log,
a pipe) a phase is printed as a line once the fit has run for a second.
"""

import contextlib
import sys
import time

__all__ = ["Display", "showing", "phase", "step"]


class Display:
    """One status line on `stream` (default stderr)."""

    def __init__(self, stream=None, *, after: int | float = 1.0):
        self.stream = sys.stderr if stream is None else stream
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.after = after
        self.t0 = time.perf_counter()
        self.text = ""
        self.steps = 0
        self.last = 0.0
        self.shown = False

    def _write(self, text: str, force: bool = False):
        now = time.perf_counter() - self.t0
        self.text = text
        if self.tty:
            self.stream.write(f"\r\033[K{text} ({now:.1f} s)")
            self.stream.flush()
            self.shown = True
        elif force or now >= self.after:
            self.stream.write(f"{text} ({now:.1f} s)\n")
            self.stream.flush()

    def phase(self, text: str):
        self.steps = 0
        self._write(text)

    def step(self, loss):
        self.steps += 1
        now = time.perf_counter()
        if now - self.last >= (0.1 if self.tty else 0.5) and now - self.t0 >= (0 if self.tty else self.after):
            self.last = now
            self._write(f"solving: step {self.steps}, 0.5*|r|^2 = {float(loss):.6g}", force=True)

    def close(self):
        if self.tty and self.shown:
            self.stream.write("\r\033[K")
            self.stream.flush()


_current: list = [None]  # the display being shown (see the module docstring)


@contextlib.contextmanager
def showing(display: "Display | None"):
    """Show `display` (None: nothing) while the block runs."""
    previous = _current[0]
    _current[0] = display
    try:
        yield display
    finally:
        _current[0] = previous
        if display is not None:
            display.close()


def phase(text: str) -> None:
    """Announce a phase on the display being shown, if any."""
    if _current[0] is not None:
        _current[0].phase(text)


def step(loss) -> None:
    """A solver step's loss (the host side of the in-program callback)."""
    if _current[0] is not None:
        _current[0].step(loss)
