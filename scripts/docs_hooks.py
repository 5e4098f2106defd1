"""MkDocs hooks for the documentation site (mkdocs.yml `hooks:`).

- The benchmarks page is the file `benchmarks/README.md`, named on the page in
  `pymdownx.snippets`' syntax (`--8<-- "benchmarks/README.md"`). The hook inserts it before
  MkDocs checks the page's links, and turns its links that leave the site
  (`../CHANGELOG.md`, relative to `benchmarks/`) into plain text: MkDocs would report them as
  broken, and the site does not include the change log.
- Two docstrings write the block matrix of eq. 5 as `[[M, C_qᵀ], [C_q, 0]] [q̈; λ]`, which
  Markdown reads as a reference link to `q̈; λ` (resp. `q̈; μ`). The text renders as written;
  only autorefs' "could not find cross-reference target" warning for exactly these two
  identifiers is dropped, so that `mkdocs build --strict` keeps failing on every other
  unresolved reference.
"""

from __future__ import annotations

import logging
import re
from pathlib import Path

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
_SNIPPET = re.compile(r'^--8<-- "(benchmarks/README\.md)"$', re.M)


def on_page_markdown(markdown, page, config, files):
    root = Path(config.config_file_path).parent

    def include(match):
        text = (root / match.group(1)).read_text(encoding="utf-8")
        return _OUTSIDE_LINK.sub(r"\1", text)

    return _SNIPPET.sub(include, markdown)
