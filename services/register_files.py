"""What `skyfuse register` writes: the aligned cloud, the estimated transform and the convergence plot.

They are staged together and renamed into place only when every one is
written, like `terrain`'s files, so a failure never leaves some of them new
and others stale or missing.
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from mapping.cloud import PointCloud
from registration.result import RegistrationResult


def write_registration(
    aligned: PointCloud,
    out: Path,
    result: RegistrationResult,
    *,
    transform_path: Path | None = None,
    plot_path: Path | None = None,
    truth: np.ndarray | None = None,
    initial: np.ndarray | None = None,
) -> list[Path]:
    """Write the aligned cloud, and the transform and plot where asked; returns the paths written."""
    from mapping.atomic import replaced_together
    from mapping.io import CloudFileError, write_cloud
    from registration.transform_file import write_transform

    plot = convergence_png(result, truth, initial) if plot_path else None  # rendered before anything is written
    targets = [Path(p) for p in (out, transform_path, plot_path) if p]
    with replaced_together(targets) as stand_ins:
        staged = iter(stand_ins)
        try:
            write_cloud(aligned, next(staged))
        except CloudFileError as exc:  # name the user's path, not the staging folder's
            raise CloudFileError(out, exc.problem) from exc
        if transform_path:
            write_transform(result.transformation, next(staged))
        if plot_path:
            next(staged).write_bytes(plot)
    if aligned.crs is None:  # write_cloud drops a stale .prj beside its file, but it wrote beside the stand-in
        Path(out).with_name(Path(out).name + ".prj").unlink(missing_ok=True)
    return targets


def convergence_curves(
    result: RegistrationResult, truth: np.ndarray | None, initial: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """(iterations, K×2 (e_trans, e_rot)) from iteration 0, the initial guess, with a truth; else (1.., cost).

    The cost of the initial guess is the method's own and not recorded, so a
    cost curve starts at iteration 1.
    """
    if truth is None:
        return np.arange(1, len(result.history) + 1), np.array([record.cost for record in result.history])
    from registration.metrics import transform_errors

    start = np.asarray(transform_errors(np.eye(4) if initial is None else initial, truth))
    errors = np.vstack([start, result.history_errors(truth)])
    return np.arange(len(errors)), errors


def convergence_figure(result: RegistrationResult, truth: np.ndarray | None, initial: np.ndarray | None = None):
    """Translational and rotational error per iteration (the paper's Figs. 14–15), or the cost without a truth."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    iterations, values = convergence_curves(result, truth, initial)
    fig, ax = plt.subplots(figsize=(7, 4), constrained_layout=True)
    if truth is not None:
        ax.plot(iterations, values[:, 0], color="tab:blue", label="e_trans")
        ax.set_ylabel("translational error (CRS units)", color="tab:blue")
        twin = ax.twinx()
        twin.plot(iterations, values[:, 1], color="tab:red", label="e_rot")
        twin.set_ylabel("rotational error (rad)", color="tab:red")
        ax.set_title(f"{result.method}: misalignment per iteration (0: the initial guess)")
    else:
        ax.plot(iterations, values, color="tab:blue")
        ax.set_ylabel("cost")
        ax.set_title(f"{result.method}: cost per iteration (pass --truth for errors)")
    ax.set_xlabel("iteration")
    return fig


def convergence_png(result: RegistrationResult, truth: np.ndarray | None, initial: np.ndarray | None = None) -> bytes:
    fig = convergence_figure(result, truth, initial)
    import matplotlib.pyplot as plt  # after convergence_figure has chosen the Agg backend

    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=110)
    plt.close(fig)
    return buffer.getvalue()
