"""MkDocs hooks for the documentation site (mkdocs.yml `hooks:`).

- Pages that include a file from outside `docs/` with `pymdownx.snippets` (the benchmarks
  page includes `benchmarks/README.md`) keep that file's links relative to its own folder;
  a link that leaves the repository's documentation (`../CHANGELOG.md`) becomes plain text.
- Two docstrings write the block matrix of eq. 5 as `[[M, C_qᵀ], [C_q, 0]] [q̈; λ]`, which
  Markdown reads as a reference link to `q̈; λ` (resp. `q̈; μ`). The text renders as written;
  only autorefs' "could not find cross-reference target" warning for exactly these two
  identifiers is dropped, so that `mkdocs build --strict` keeps failing on every other
  unresolved reference.
"""

from __future__ import annotations

import logging
import re

# Identifiers of bracketed math that Markdown parses as reference links (not references).
MATH_NOT_REFERENCES = ("q̈; λ", "q̈; μ")


class _DropMathReferences(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        msg = record.getMessage()
        return not any(f"cross-reference target '{m}'" in msg for m in MATH_NOT_REFERENCES)


def on_startup(command, dirty):
    # A logger's filters see only the records it creates: filter each of autorefs' loggers.
    names = {n for n in logging.root.manager.loggerDict if "mkdocs_autorefs" in n}
    names |= {f"mkdocs.plugins.mkdocs_autorefs._internal.{m}"
              for m in ("plugin", "references", "backlinks")}
    for name in names:
        logging.getLogger(name).addFilter(_DropMathReferences())


_OUTSIDE_LINK = re.compile(r"\[([^\]]+)\]\((\.\./[^)\s]+)\)")


def on_page_markdown(markdown, page, config, files):
    if page.file.src_uri == "benchmarks.md":
        markdown = _OUTSIDE_LINK.sub(r"\1", markdown)
    return markdown
