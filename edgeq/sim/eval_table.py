"""The evaluate table as text: the one definition ``edgeq evaluate`` and the recipe's stage print."""

from __future__ import annotations

import sys
from typing import Any


def evaluate_text(report: Any, backend: str) -> str:
    """The evaluate table (the one definition the command and recipes print) and its two summary lines."""
    from rich.table import Table

    table = Table(title=f"edgeq evaluate {report.model} ({backend})")
    for col in ("scenario", "runs", "completion %", "grasp success %", "action efficiency %"):
        table.add_column(col, justify="left" if col == "scenario" else "right")
    rows = report.rows()
    for i, row in enumerate(rows):
        table.add_row(*row, end_section=i == len(rows) - 2)
    t = report.timing()
    fmt = {k: ("-" if v is None else f"{v:.1f}") for k, v in t.items()}
    lines = [
        f"runtime: {report.config.get('runtime', backend)}",
        f"median ms per step: heightmap {fmt['heightmap_ms']}, policy {fmt['policy_ms']}, "
        f"sim {fmt['sim_ms']} (push {fmt['push_ms']}, grasp {fmt['grasp_ms']}); "
        f"{int(t['steps'] or 0)} steps; runs end at {report.config['max_actions']} actions or "
        f"{report.config['max_failures']} consecutive failures",
        report.pushes_text(),
    ]
    return render(table) + "\n".join(lines)


def render(table: Any) -> str:
    """A rich table as text: the terminal's width on one, never cut in a log (edgeq.progress.console)."""
    import io

    from rich.console import Console

    from ..progress import LOG_WIDTH, is_terminal

    buf = io.StringIO()
    width = Console().width if is_terminal(sys.stdout) else LOG_WIDTH
    Console(file=buf, width=width, force_terminal=False, color_system=None).print(table)
    return buf.getvalue()
