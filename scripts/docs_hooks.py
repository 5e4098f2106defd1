"""MkDocs hooks for the documentation site (mkdocs.yml `hooks:`).

- The benchmarks page is the file `benchmarks/README.md`, named on the page in
  `pymdownx.snippets`' syntax (`--8<-- "benchmarks/README.md"`). The hook inserts it before
  MkDocs checks the page's links, and turns its links that leave the site
  (`../CHANGELOG.md`, relative to `benchmarks/`) into plain text: MkDocs would report them as
  broken, and the site does not include the change log.
"""

from __future__ import annotations

import re
from pathlib import Path

_OUTSIDE_LINK = re.compile(r"\[([^\]]+)\]\((\.\./[^)\s]+)\)")
_SNIPPET = re.compile(r'^--8<-- "(benchmarks/README\.md)"$', re.M)


def on_page_markdown(markdown, page, config, files):
    root = Path(config.config_file_path).parent

    def include(match):
        text = (root / match.group(1)).read_text(encoding="utf-8")
        return _OUTSIDE_LINK.sub(r"\1", text)

    return _SNIPPET.sub(include, markdown)
