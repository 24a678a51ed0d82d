"""A run's report as a small structured document, rendered to markdown and to HTML.

A report is built once as a ``Document``: a title, opening blocks and ``Section``s, each a
heading and a tuple of blocks:

  Paragraph  text with two inline marks, ``**bold**`` and ```code```
  Table      header + rows of cell text (same inline marks); ``id`` names it in the HTML
  Figure     an image file (PNG, GIF, SVG, JPEG), its path relative to the report's folder
  Code       preformatted text (a configuration, a command line)
  Bullets    a list of items

``to_markdown`` writes it as GitHub markdown, figures as links to their files.
``to_html`` writes one self-contained page: every figure inline as a base64 ``data:`` URI,
the style in the page (``templates/report.html.j2``, Jinja2 with autoescaping on), no
external CSS, scripts or fonts, so it opens offline in any browser. A missing figure file
is shown as a line naming it, not a broken image. ``write`` writes ``report.md`` and
``report.html`` side by side.

A report's content is a list of functions, each returning one ``Section`` (or None when
the run has nothing for it), so a new section is one new function.
"""

from __future__ import annotations

import base64
import dataclasses
import os
import re

import jinja2
import markupsafe

from preco_jax import io


@dataclasses.dataclass(frozen=True)
class Paragraph:
    text: str


@dataclasses.dataclass(frozen=True)
class Table:
    header: tuple[str, ...]
    rows: tuple[tuple[str, ...], ...]
    id: str | None = None

    def __post_init__(self):
        for r in self.rows:
            if len(r) != len(self.header):
                raise ValueError(
                    f"table row {r!r} has {len(r)} cells for {len(self.header)} columns"
                )


@dataclasses.dataclass(frozen=True)
class Figure:
    path: str  # relative to the report's folder
    caption: str


@dataclasses.dataclass(frozen=True)
class Code:
    text: str
    language: str = ""


@dataclasses.dataclass(frozen=True)
class Bullets:
    items: tuple[str, ...]


Block = Paragraph | Table | Figure | Code | Bullets


@dataclasses.dataclass(frozen=True)
class Section:
    heading: str
    blocks: tuple[Block, ...]


@dataclasses.dataclass(frozen=True)
class Document:
    title: str
    intro: tuple[Block, ...]
    sections: tuple[Section, ...]


def table(header, rows, id: str | None = None) -> Table:
    """A ``Table`` from any iterables of cells (converted with ``str``)."""
    return Table(tuple(map(str, header)), tuple(tuple(map(str, r)) for r in rows), id)


def section(heading: str, *blocks: Block | None) -> Section:
    """A ``Section`` of the blocks that are not None."""
    return Section(heading, tuple(b for b in blocks if b is not None))


# ---------------------------------------------------------------------------- markdown


def _md_block(b: Block) -> list[str]:
    if isinstance(b, Paragraph):
        return [b.text]
    if isinstance(b, Table):
        return [
            "| " + " | ".join(b.header) + " |",
            "|" + "---|" * len(b.header),
            *("| " + " | ".join(r) + " |" for r in b.rows),
        ]
    if isinstance(b, Figure):
        return [f"![{b.caption}]({b.path})"]
    if isinstance(b, Code):
        return [f"```{b.language}", b.text, "```"]
    if isinstance(b, Bullets):
        return [f"- {item}" for item in b.items]
    raise TypeError(f"not a report block: {b!r}")


def to_markdown(doc: Document) -> str:
    """The document as markdown: ``# title``, ``## heading`` per section, a blank line after
    every block."""
    lines = [f"# {doc.title}", ""]
    for b in doc.intro:
        lines += [*_md_block(b), ""]
    for s in doc.sections:
        lines += [f"## {s.heading}", ""]
        for b in s.blocks:
            lines += [*_md_block(b), ""]
    return "\n".join(lines)


# ---------------------------------------------------------------------------- HTML

_MIME = {
    ".png": "image/png",
    ".gif": "image/gif",
    ".svg": "image/svg+xml",
    ".jpg": "image/jpeg",
    ".jpeg": "image/jpeg",
}


def inline(text: str) -> markupsafe.Markup:
    """``text`` HTML-escaped, with ```code``` and ``**bold**`` as ``<code>`` and ``<strong>``."""
    out = []
    for i, part in enumerate(re.split(r"`([^`]*)`", text)):
        escaped = str(markupsafe.escape(part))
        if i % 2:
            out.append(f"<code>{escaped}</code>")
        else:
            out.append(re.sub(r"\*\*(.+?)\*\*", r"<strong>\1</strong>", escaped))
    return markupsafe.Markup("".join(out))


def data_uri(path: str) -> str | None:
    """The file at ``path`` as a base64 ``data:`` URI, or None when there is no such file."""
    mime = _MIME.get(os.path.splitext(path)[1].lower())
    if mime is None:
        raise ValueError(f"{path}: not an image type a report can inline ({', '.join(_MIME)})")
    if not os.path.isfile(path):
        return None
    with open(path, "rb") as f:
        return f"data:{mime};base64,{base64.b64encode(f.read()).decode('ascii')}"


def _slug(text: str, taken: set[str]) -> str:
    base = re.sub(r"[^a-z0-9]+", "-", text.lower()).strip("-")[:48] or "section"
    slug, n = base, 1
    while slug in taken:
        n += 1
        slug = f"{base}-{n}"
    taken.add(slug)
    return slug


_ENV = jinja2.Environment(
    loader=jinja2.PackageLoader("preco_jax", "templates"),
    autoescape=True,
    undefined=jinja2.StrictUndefined,
    trim_blocks=True,
    lstrip_blocks=True,
)
_ENV.filters["inline"] = inline


def to_html(doc: Document, base_dir: str) -> str:
    """The document as one self-contained HTML page; figure paths are read from
    ``base_dir``."""
    taken: set[str] = set()
    sections = [
        {"heading": s.heading, "id": _slug(s.heading, taken), "blocks": s.blocks}
        for s in doc.sections
    ]
    return _ENV.get_template("report.html.j2").render(
        doc=doc,
        sections=sections,
        image=lambda f: data_uri(os.path.join(base_dir, f.path)),
        kind=lambda b: type(b).__name__,
    )


def write(doc: Document, directory: str, name: str = "report") -> tuple[str, str]:
    """Writes ``<name>.md`` and ``<name>.html`` into ``directory``; returns their paths."""
    md, html = (os.path.join(directory, f"{name}.{ext}") for ext in ("md", "html"))
    io.write_text(md, to_markdown(doc))
    io.write_text(html, to_html(doc, directory))
    return md, html
