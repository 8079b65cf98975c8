"""`python -m pds.server.learning.worker <job folder>`: one learning job of the API, in a
process of its own (`pds.server.api.learning_jobs` starts it, times it and kills it to cancel).
The API's process never loads the learners (scipy, scikit-learn, cvxpy) and never spends its
event loop on a fit.

The job folder holds `request.json`: `{"set": <DemonstrationSetCreate>, "job":
<LearningJobCreate>}`. The worker builds the demonstration set (`demonstration_set`: resampled,
smoothed, differentiated, checked), learns it with `run.learn_demonstrations` into `out/`, and
reads back the task it wrote, with the model inline, so that the stored task needs no file.

On stdout, one JSON object per line:

- `{"progress": 0.42, "stage": "learning (lpvds)"}` as it goes (the learner's own progress);
- at the end, `{"ok": true, "task": <TaskSpec as JSON>, "report": <report.json>}` or
  `{"ok": false, "detail": "<one line: what and why>"}` (a bad set, a failed solve, a
  certificate that does not hold: nothing is stored).

Exit status 0 after either last line; anything else is a crash, whose stderr the API reports.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

__all__ = ["main", "run_job"]


def _say(message: dict[str, Any]) -> None:
    sys.stdout.write(json.dumps(message) + "\n")
    sys.stdout.flush()


def run_job(folder: Path) -> dict[str, Any]:
    """Learn the job in `folder` (module docstring); its last message."""
    import numpy as np

    from pds.protocol.learning import DemonstrationSetCreate, LearningJobCreate
    from pds.protocol.task import SpecError, load_task
    from pds.server.learning.demo_sources import UNIT_SCALE
    from pds.server.learning.demonstrations import demonstration_set
    from pds.server.learning.model import LearningError
    from pds.server.learning.run import learn_demonstrations

    document = json.loads((folder / "request.json").read_text())
    body = DemonstrationSetCreate.model_validate(document["set"])
    job = LearningJobCreate.model_validate(document["job"])
    scale = UNIT_SCALE[body.units]
    strokes = []
    for stroke in body.strokes:
        rows = np.asarray(stroke, dtype=np.float64)
        strokes.append((rows[:, 0], rows[:, 1:] * scale))
    attractor = None if body.attractor is None else np.asarray(body.attractor) * scale
    try:
        demos = demonstration_set(
            strokes,
            attractor=attractor,
            name=body.name,
            source=f"demonstration set {body.name!r} ({len(strokes)} strokes, {body.units})",
        )
        report = learn_demonstrations(
            demos,
            job.method,
            folder / "out",
            progress=lambda fraction, stage: _say({"progress": round(fraction, 4), "stage": stage}),
            seed=job.seed,
            plane=job.plane,
        )
        spec = load_task(folder / "out" / report.files["task"])
    except LearningError as err:
        return {"ok": False, "detail": str(err)}
    except ModuleNotFoundError as err:
        return {
            "ok": False,
            "detail": f"this install of pds cannot learn: {err.name} is missing (install the "
            "learn extra: pip install 'pds[learn]'; in the image, PDS_EXTRAS=server,learn)",
        }
    except SpecError as err:
        return {"ok": False, "detail": f"the learned task does not load back: {err}"}
    return {
        "ok": True,
        "task": spec.model_dump(mode="json"),
        "report": report.as_dict(),
        "figure": str(folder / "out" / report.files["figure"]),
    }


def main(argv: list[str] | None = None) -> int:
    arguments = sys.argv[1:] if argv is None else argv
    if len(arguments) != 1:
        sys.stderr.write("usage: python -m pds.server.learning.worker <job folder>\n")
        return 2
    _say(run_job(Path(arguments[0])))
    return 0


if __name__ == "__main__":
    sys.exit(main())
