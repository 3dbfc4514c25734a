"""MkDocs hook: links inside the tutorial pages point at pages of the site.

The tutorials are jupytext scripts rendered by mkdocs-jupyter, which leaves the links of
their Markdown cells as written; those are written for the repository (``../transfer.md``,
``mpc_gp.py``), where they work. With directory URLs a tutorial page lives one level
deeper (``tutorials/NAME/``), so here ``../X.md`` becomes ``../../X/`` and ``Y.py`` a
sibling tutorial ``../Y/``. Links with a scheme or an anchor-only target are left alone.
"""

from __future__ import annotations

import re

_HREF = re.compile(r'href="(?P<target>[^":#?]+?\.(?:md|py))(?P<anchor>#[^"]*)?"')


def _rewrite(match: re.Match) -> str:
    target, anchor = match["target"], match["anchor"] or ""
    stem = target.rsplit(".", 1)[0]
    if stem.startswith("../"):
        new = "../../" + stem[3:] + "/"
    elif "/" not in stem:
        new = "../" + stem + "/"
    else:
        return match.group(0)
    return f'href="{new}{anchor}"'


def on_page_content(html: str, page, config, files) -> str:  # noqa: ARG001 (MkDocs API)
    src = page.file.src_uri
    if src.startswith("tutorials/") and src.endswith(".py") and config.get("use_directory_urls",
                                                                            True):
        return _HREF.sub(_rewrite, html)
    return html
