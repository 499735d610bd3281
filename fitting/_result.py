"""`FitResult`: fitted values, standard errors, correlations, warnings, codes, timings."""

import dataclasses
import json

import numpy as np

import difftrace as dt

from ._goodness import Goodness

__all__ = ["FitResult"]

#: A solve that ended more than this many standard errors from the least-squares minimum
#: its final derivatives point to is flagged (`FitResult.remaining`).
SHORT = 0.1


@dataclasses.dataclass
class FitResult:
    """What a fit found and how far to trust it.

    - `scene`: the input scene with the fitted materials.
    - `names`, `values`: the free parameters (physical units) in order.
    - `stderr`: standard errors from the Gauss-Newton covariance ``sigma^2 (J^T J)^-1``
      at the solution (NaN where not identifiable or on a bound); `sigma` is the noise
      level used (given, or estimated from the residual).
    - `correlation`: correlation matrix of the parameters with finite `stderr`.
    - `at_bound`: names of the parameters that ended on a bound (ci, cs at 0 or 1).
    - `warnings`: identifiability and solver warnings, in words.
    - `result`, `success`, `steps`: optimistix's result code, whether it reports success,
      and the number of solver steps (with the Gauss-Newton steps `fit` takes after a
      solve that stopped short of its minimum, see `remaining`).
    - `cost`: 0.5 * sum of squared weighted residuals; `rms`: their root mean square.
    - `compile_s`, `run_s`: compile time of the solve, and its run time once compiled
      (with those of a restart, and of the fit to the decoded values where the target
      was checked for sRGB codes).
    - `start`, `truth`: the starting values, and the true ones where known.
    - `goodness`: whether the fitted model explains the target to its noise
      (`fitting.Goodness`: verdict "consistent", "misfit" or "unknown", with the chi^2
      test or the noise estimated from the target, and where the residual lies); a
      misfit also adds a warning. None where the driver had no image to compare.
    - `remaining`: how far the solve ended from the least-squares minimum its final
      derivatives point to (the Gauss-Newton step), in standard errors, the largest
      over the parameters; above `fitting.SHORT` (0.1) `fit` and `fit_batch` take up to
      three Gauss-Newton steps in the parameters with a standard error (each kept only
      if it lowers the cost), and where it stays above, a warning says so (a float32
      solve limited by rounding, or loose `rtol`/`atol`). NaN where no standard error
      exists.
    - `robust_stderr`: White's heteroscedasticity-consistent ("sandwich") standard
      errors, ``(J^T J)^-1 J^T diag(r^2) J (J^T J)^-1``, for the parameters off their
      bounds (NaN elsewhere): right where the noise level varies over the image (photon
      noise), where `stderr` assumes one level; noisy themselves for a parameter few
      pixels inform. Where the residual grows with brightness and they differ from
      `stderr`'s by more than 1.2x, a warning names them. None where not computed.
    - `intervals`: for each object whose es has a standard error, ``name: {"68%": (low,
      high), "95%": (low, high)}``: the es the image allows within chi^2 + 1 and + 4 of
      the best fit, from the profile of the sum of squares over es (the best (ci, cs)
      at each es; None for a side not reached within es in [0.1, 1e4]), and the range
      of its cs along them. A warning names each es whose error bar is too narrow
      (`fitting._profile`). Where the image may not show the object's highlight at all
      (noise alone fits one as well in more than 5% of images, `fitting._detect`), the
      95% range is ``(None, None)`` and cs's runs from 0 to the largest cs the image
      allows at any es; in more than 32%, the 68% one too, and es's standard error is
      NaN (cs's too, where its 68% range reaches beyond two of them). Empty where the fit is antialiased or
      frees the lights, and for a noise-free target (nothing to check).
    - `better`: for each object whose exponent's profile found a value fitting the image
      better than the solution (chi^2 lower by more than 1: the solve ended in a local
      minimum of that es), its index: ``(es, cs)`` there. `fit` (with `restart`) fits
      again from there and keeps the lower cost; a warning names each.
    """

    scene: dt.Scene
    names: list
    values: np.ndarray
    stderr: np.ndarray
    correlation: np.ndarray
    sigma: float
    at_bound: list
    warnings: list
    result: str
    success: bool
    steps: int
    cost: float
    rms: float
    compile_s: float
    run_s: float
    solver: str
    start: np.ndarray
    truth: np.ndarray | None = None
    goodness: Goodness | None = None
    remaining: float = float("nan")
    intervals: dict = dataclasses.field(default_factory=dict)
    robust_stderr: np.ndarray | None = None
    better: dict = dataclasses.field(default_factory=dict)

    def value(self, name: str) -> float:
        return float(self.values[self.names.index(name)])

    def max_relative_error(self) -> float:
        """Largest |fitted - true| / max(|true|, 1e-12) over the free parameters."""
        if self.truth is None:
            raise ValueError("no true values are known for this fit")
        return float(np.max(np.abs(self.values - self.truth) / np.maximum(np.abs(self.truth), 1e-12)))

    def _against_truth(self) -> str:
        """The largest relative error over the parameters whose truth is not 0, and the
        largest difference where it is 0 (a relative error against 0 is no number to
        read: a cs of 3.6e-7 for a true 0 would print as 3.6e5)."""
        t, v = np.asarray(self.truth, np.float64), np.asarray(self.values, np.float64)
        zero = np.abs(t) < 1e-12
        diff = np.abs(v - t)
        parts = []
        if (~zero).any():
            parts.append(f"max relative error against the truth: {np.max(diff[~zero] / np.abs(t[~zero])):.3g}")
        if zero.any():
            k = np.flatnonzero(zero)[np.argmax(diff[zero])]
            parts.append(f"where the truth is 0, the largest difference: {diff[k]:.3g} ({self.names[k]})")
        return "; ".join(parts)

    def summary(self) -> str:
        """A table: per parameter, true value (if known), start, fitted ± standard error."""
        head = f"{'parameter':<18} {'true':>10} {'start':>10} {'fitted':>12} {'± stderr':>10}"
        lines = [head, "-" * len(head)]
        for i, n in enumerate(self.names):
            true = f"{self.truth[i]:10.5g}" if self.truth is not None else f"{'':>10}"
            se = f"{self.stderr[i]:10.2g}" if np.isfinite(self.stderr[i]) else f"{'n/a':>10}"
            mark = "  (bound)" if n in self.at_bound else ""
            lines.append(f"{n:<18} {true} {self.start[i]:10.5g} {self.values[i]:12.7g} {se}{mark}")
        lines.append("")
        status = "converged" if self.success else "NOT converged"
        if self.goodness is not None and self.goodness.understated():
            status += " (its residual above the noise given, at the target's own)"
        elif self.goodness is not None and self.goodness.verdict == "misfit":
            status += " to a MISFIT"
        if self.remaining > SHORT:
            status += f", {self.remaining:.2g} standard errors SHORT of the minimum"
        rms = f"{self.rms:.3g}" if np.isfinite(self.rms) else "n/a (no fitted pixel)"
        lines.append(
            f"solver {self.solver}: {status} ({self.result}), {self.steps} steps, rms residual {rms}, "
            f"compile {self.compile_s:.2f} s, run {1e3 * self.run_s:.1f} ms"
        )
        if self.goodness is not None:
            lines.append(str(self.goodness))
        if self.truth is not None:
            lines.append(self._against_truth())
        for w in self.warnings:
            lines.append(f"warning: {w}")
        return "\n".join(lines)

    def to_dict(self) -> dict:
        def num(x):
            return None if not np.isfinite(x) else float(x)

        params = {}
        for i, n in enumerate(self.names):
            params[n] = {
                "value": float(self.values[i]),
                "stderr": num(self.stderr[i]),
                "start": float(self.start[i]),
                "at_bound": n in self.at_bound,
            }
            if self.robust_stderr is not None:
                params[n]["robust_stderr"] = num(self.robust_stderr[i])
            if self.truth is not None:
                params[n]["true"] = float(self.truth[i])
        return {
            "solver": self.solver,
            "result": self.result,
            "success": self.success,
            "steps": self.steps,
            "cost": self.cost,
            "rms": self.rms,
            "sigma": num(self.sigma),
            "compile_s": self.compile_s,
            "run_s": self.run_s,
            "parameters": params,
            "correlation": [[num(v) for v in row] for row in self.correlation],
            "goodness": None if self.goodness is None else self.goodness.to_dict(),
            "remaining": num(self.remaining),
            "intervals": {k: {lv: list(b) for lv, b in v.items()} for k, v in self.intervals.items()},
            "better": {f"objects[{o}]": {"es": es, "cs": cs} for o, (es, cs) in self.better.items()},
            "warnings": list(self.warnings),
            "scene": dt.scene_to_dict(self.scene),
        }

    def to_json(self, path=None) -> str:
        """The result as JSON text; written to `path` (whole or not at all) if given."""
        text = json.dumps(self.to_dict(), indent=2) + "\n"
        if path is not None:
            import os
            import tempfile

            dt.check_writable(path, "result file")
            fd, tmp = tempfile.mkstemp(dir=os.path.dirname(os.path.abspath(path)), suffix=".json")
            try:
                with os.fdopen(fd, "w") as f:
                    f.write(text)
                os.replace(tmp, path)
            except BaseException:
                if os.path.exists(tmp):
                    os.remove(tmp)
                raise
        return text
