"""Markdown report whose every number is also a row of ``metrics.csv``.

Numbers enter the Markdown only through :meth:`Numbers.fmt`, which records
``(run, subset, metric, value, display)``; ``display`` is the exact text printed. The
prose holds no other digits (parameters are printed through the registry too), so a
reader can check every figure of ``report.md`` against ``metrics.csv``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import pandas as pd

__all__ = ["Numbers", "markdown_table", "NUMBER_PATTERN"]

#: A number as it appears in the Markdown (digits not glued to a word or file name).
NUMBER_PATTERN = r"(?<![\w.])-?\d+(?:\.\d+)?(?![\w.])"


@dataclass
class Numbers:
    """Registry of every number printed in the report."""

    rows: list[dict] = field(default_factory=list)

    def fmt(
        self, value: float | int | None, run: str, subset: str, metric: str, spec: str = ".2f"
    ) -> str:
        """Format ``value`` for the Markdown and record it.

        Parameters
        ----------
        value
            The number (``None`` or NaN prints as an en dash and is recorded as empty).
        run, subset, metric
            Where the number belongs.
        spec
            Python format spec (``"d"`` for counts).

        Returns
        -------
        str
            The text to print.
        """
        if value is None or (isinstance(value, float) and not math.isfinite(value)):
            self.rows.append(
                {
                    "run": run,
                    "subset": subset,
                    "metric": metric,
                    "value": float("nan"),
                    "display": "",
                }
            )
            return "–"
        text = format(int(value), spec) if spec == "d" else format(float(value), spec)
        if text.startswith("-") and float(text) == 0:
            text = text[1:]
        self.rows.append(
            {"run": run, "subset": subset, "metric": metric, "value": value, "display": text}
        )
        return text

    def record(self, value: float, run: str, subset: str, metric: str) -> None:
        """Record a number that goes to the CSV only (not printed)."""
        self.rows.append(
            {"run": run, "subset": subset, "metric": metric, "value": value, "display": ""}
        )

    def frame(self) -> pd.DataFrame:
        """The registry as the ``metrics.csv`` table (duplicates dropped)."""
        df = pd.DataFrame(self.rows, columns=["run", "subset", "metric", "value", "display"])
        df = df.drop_duplicates(["run", "subset", "metric", "display"])
        key = ["run", "subset", "metric"]
        shown = df.groupby(key)["display"].transform(lambda d: (d != "").any())
        df = df[(df["display"] != "") | ~shown]
        return df.reset_index(drop=True)


def markdown_table(header: list[str], rows: list[list[str]]) -> str:
    """A GitHub-flavoured Markdown table."""
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)
