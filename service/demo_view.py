"""The demo's live view of an episode: the kitchen, the robot's action, the blending weights.

On a terminal it redraws in place (rich); otherwise it prints one line per step.
"""

from __future__ import annotations

import sys
import time
from types import TracebackType
from typing import Any

from service.schema import ActResponse

ACTIONS = ("stay", "left", "right", "down", "up")


class EpisodeView:
    """A context manager; call :meth:`update` once per step."""

    def __init__(self, steps: int, delay_s: float = 0.15) -> None:
        self.steps, self.delay_s = steps, delay_s
        self.tty = sys.stdout.isatty()
        self._live: Any = None

    def __enter__(self) -> EpisodeView:
        if self.tty:
            from rich.live import Live

            self._live = Live(refresh_per_second=20)
            self._live.__enter__()
        else:
            print("step  action  task_weight  human's goal probs (top)     blend weight of that goal")
        return self

    def __exit__(self, kind: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        if self._live is not None:
            self._live.__exit__(kind, exc, tb)

    def update(self, step: int, kitchen: str, answer: ActResponse) -> None:
        other = answer.others[0]
        top = max(other.goal_probs, key=other.goal_probs.__getitem__)
        if not self.tty:
            print(f"{step:>4}  {answer.action:>6}  {answer.task_weight:>11.3f}  "
                  f"{top:>16} {other.goal_probs[top]:.2f}          {other.weights.get(top, 0.0):.3f}")
            return
        from rich.console import Group
        from rich.panel import Panel
        from rich.table import Table

        weights = Table(title="blending", show_edge=False)
        weights.add_column("human's goal")
        weights.add_column("p (GI model)", justify="right")
        weights.add_column("ŵ (blend weight)", justify="right")
        for goal, p in sorted(other.goal_probs.items(), key=lambda kv: -kv[1])[:4]:
            bar = "█" * round(20 * other.weights.get(goal, 0.0))
            weights.add_row(goal, f"{p:.2f}", f"{other.weights.get(goal, 0.0):.2f} {bar}")
        header = (f"step {step + 1}/{self.steps}   robot: {ACTIONS[answer.action]:<5}   "
                  f"task weight w_t = {answer.task_weight:.2f}   served by {answer.versions['task']}")
        self._live.update(Panel(Group(header, "", kitchen, weights), title="coexist — live episode"))
        time.sleep(self.delay_s)
