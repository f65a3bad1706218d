r"""The LaTeX tables of the studies: one booktabs writer for every table in ``paper/tables``.

A table is a head, then sections of rows, each under a rule and, where it has one, a title
across every column (an env's name, say)::

    >>> body = [Section([["AIRL", "0.47"]], title="racecar")]
    >>> print(latex_table("lc", [["method", "collisions"]], body, caption="An example.",
    ...                   label="tab:example"))
    \begin{table}[t]
    \centering
    \small
    \resizebox{\ifdim\width>\linewidth\linewidth\else\width\fi}{!}{%
    \begin{tabular}{lc}
    \toprule
    method & collisions \\
    \midrule
    \multicolumn{2}{l}{racecar} \\
    AIRL & 0.47 \\
    \bottomrule
    \end{tabular}}
    \caption{An example.}
    \label{tab:example}
    \end{table}
    <BLANKLINE>
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from dataclasses import dataclass

FIT = r"\resizebox{\ifdim\width>\linewidth\linewidth\else\width\fi}{!}{%"
"""Shrinks a table to the line width only when it is wider (needs graphicx)."""


@dataclass(frozen=True)
class Section:
    """Rows of cells under a rule, with a title across the columns where one is given."""

    rows: Sequence[Sequence[str]]
    """Each row's cells, already LaTeX."""
    title: str | None = None
    """A line across every column above the rows (none: the rule alone)."""


def latex_table(
    columns: str,
    head: Sequence[Sequence[str] | str],
    sections: Sequence[Section],
    *,
    caption: str,
    label: str,
    size: str = "small",
    column_separation: str | None = None,
) -> str:
    r"""A booktabs table in a floating ``table``, shrunk to the line width where wider.

    Parameters
    ----------
    columns
        The tabular's column spec (``"lcc"``); its letters count the columns.
    head
        The head's lines: a row of cells, or a line of LaTeX as it is (a ``\cmidrule``).
    sections
        The body: each section under a ``\midrule``.
    caption, label
        The float's caption (LaTeX) and label.
    size
        The font size command without its backslash (``small``; Table 1 ``scriptsize``).
    column_separation
        ``\tabcolsep`` where it is not the class's (e.g. ``3pt``).
    """
    lines = [r"\begin{table}[t]", r"\centering", "\\" + size]
    if column_separation is not None:
        lines.append(rf"\setlength{{\tabcolsep}}{{{column_separation}}}")
    lines += [FIT, tabular(columns, head, sections) + "}"]  # the brace closes FIT's box
    lines += [rf"\caption{{{caption}}}", rf"\label{{{label}}}", r"\end{table}"]
    return "\n".join(lines) + "\n"


def tabular(columns: str, head: Sequence[Sequence[str] | str], sections: Sequence[Section]) -> str:
    """The booktabs ``tabular`` of :func:`latex_table`, alone (for a float of its own)."""
    width = len(re.sub(r"\{[^}]*\}|[^a-zA-Z]", "", columns))  # p{3cm} is one column
    lines = [rf"\begin{{tabular}}{{{columns}}}", r"\toprule"]
    lines += [line if isinstance(line, str) else _row(line) for line in head]
    for section in sections:
        lines.append(r"\midrule")
        if section.title is not None:
            lines.append(rf"\multicolumn{{{width}}}{{l}}{{{section.title}}} \\")
        lines += [_row(row) for row in section.rows]
    lines += [r"\bottomrule", r"\end{tabular}"]
    return "\n".join(lines)


def _row(cells: Sequence[str]) -> str:
    return " & ".join(cells) + r" \\"
