"""docs/img/run_je.png: the four figures of one run (paths, speed, stimulation, best so far) as
one picture, from its run file.

python tools/run_figure.py RUN.mcap docs/img/run_je.png
"""

from __future__ import annotations

import sys

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from arm26 import plots  # noqa: E402
from arm26.experiment import load_result  # noqa: E402


def main(run_file: str, out: str) -> None:
    res = load_result(run_file)
    task_mode = (res.config.get("constraint") or {}).get("mode") == "task"
    quantity = "J_opt" if task_mode else "J_total"
    fig, ax = plt.subplots(2, 2, figsize=(10, 7.5))
    plots.hand_paths([t for _, _, t in res.top], res.task, res.model, ax=ax[0, 0],
                     title="five best hand paths")
    plots.speed_profiles([res.best_traj], labels=[f"best (episode {res.best_index})"],
                         ax=ax[0, 1], title="speed profile")
    plots.stimulations(res.best_u, res.model.muscle_names, ax=ax[1, 0],
                       title="stimulation of the best")
    plots.best_so_far(res.best_so_far, ax=ax[1, 1], title=f"best {quantity} so far",
                      n_init=res.config["n_init"], label=quantity)
    fig.suptitle(f"python -m arm26.run --cost {res.cost} ({'task' if task_mode else 'penalty'} "
                 f"mode; {res.config['optimizer']}, {len(res.J)} episodes): best {quantity} "
                 f"{res.best_J:.4g}")
    fig.tight_layout()
    fig.savefig(out, dpi=80)


if __name__ == "__main__":
    if len(sys.argv) != 3:
        raise SystemExit(__doc__)
    main(sys.argv[1], sys.argv[2])
