"""Help text for the subcommands: paragraphs filled by hand, tables and examples kept.

argparse's raw formatter keeps the examples and option tables as written, so the prose
paragraphs are filled here.
"""

from __future__ import annotations

import textwrap


def fill_paragraphs(*paragraphs: str) -> str:
    """Paragraphs filled to 88 columns; paragraphs whose lines all start with two spaces are
    kept as they are (tables and examples)."""
    out = []
    for para in paragraphs:
        lines = para.split("\n")
        if all(line.startswith("  ") for line in lines):
            out.append(para)
        else:
            out.append(textwrap.fill(" ".join(lines), 88))
    return "\n\n".join(out)
