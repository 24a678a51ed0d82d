"""The report document: markdown and HTML renderings of one source; the HTML page is
self-contained, escaped, and opens in a real browser with every image decoded."""

import base64
import re

import numpy as np
import pytest
from PIL import Image

from preco_jax import report_doc as doc


def _images(tmp_path):
    """A 64x48 PNG and an animated 40x30 GIF of two frames, in ``tmp_path/figs``."""
    (tmp_path / "figs").mkdir()
    ramp = np.linspace(0, 255, 64 * 48 * 3).reshape(48, 64, 3).astype(np.uint8)
    Image.fromarray(ramp).save(tmp_path / "figs" / "ramp.png")
    frames = [Image.new("RGB", (40, 30), c) for c in ((200, 30, 30), (30, 30, 200))]
    frames[0].save(
        tmp_path / "figs" / "anim.gif",
        save_all=True,
        append_images=frames[1:],
        duration=200,
        loop=0,
    )
    return {"figs/ramp.png": (64, 48), "figs/anim.gif": (40, 30)}


def _document():
    return doc.Document(
        "Run of `size`",
        (doc.Paragraph("**Reduced** run <not a tag> & more"),),
        (
            doc.section(
                "Headline",
                doc.Paragraph("The `rest` window; <script>alert(1)</script>"),
                doc.table(
                    ["seed", "CE <nats>"], [[0, "1.1 [1.0, 1.2]"], [1, "**0.9**"]], id="headline"
                ),
                None,
                doc.Bullets(("one", "two `x`")),
            ),
            doc.section(
                "Figures",
                doc.Figure("figs/ramp.png", "a ramp"),
                doc.Figure("figs/anim.gif", "an animation"),
                doc.Figure("figs/missing.png", "never drawn"),
            ),
            doc.section("Configuration", doc.Code('{"a": 1, "b": "<c>"}', "json")),
        ),
    )


def test_markdown_rendering():
    assert doc.to_markdown(_document()) == "\n".join(
        [
            "# Run of `size`",
            "",
            "**Reduced** run <not a tag> & more",
            "",
            "## Headline",
            "",
            "The `rest` window; <script>alert(1)</script>",
            "",
            "| seed | CE <nats> |",
            "|---|---|",
            "| 0 | 1.1 [1.0, 1.2] |",
            "| 1 | **0.9** |",
            "",
            "- one",
            "- two `x`",
            "",
            "## Figures",
            "",
            "![a ramp](figs/ramp.png)",
            "",
            "![an animation](figs/anim.gif)",
            "",
            "![never drawn](figs/missing.png)",
            "",
            "## Configuration",
            "",
            "```json",
            '{"a": 1, "b": "<c>"}',
            "```",
            "",
        ]
    )


def test_html_is_escaped_self_contained_and_inlines_figures(tmp_path):
    _images(tmp_path)
    page = doc.to_html(_document(), str(tmp_path))
    assert "<script" not in page and "&lt;script&gt;alert(1)&lt;/script&gt;" in page
    assert "<strong>Reduced</strong> run &lt;not a tag&gt; &amp; more" in page
    assert "The <code>rest</code> window" in page and "<td><strong>0.9</strong></td>" in page
    assert "<th>CE &lt;nats&gt;</th>" in page and '<table id="headline">' in page
    assert "{&#34;a&#34;: 1, &#34;b&#34;: &#34;&lt;c&gt;&#34;}" in page
    assert "<title>Run of size</title>" in page
    # Nothing is fetched: every src/href is a data: URI or an anchor, no stylesheet links.
    refs = re.findall(r'(?:src|href)="([^"]*)"', page)
    assert refs and all(r.startswith(("data:", "#")) for r in refs), refs
    assert "<link" not in page and "url(" not in page and "@import" not in page
    srcs = re.findall(r'<img src="data:(image/\w+);base64,([^"]+)"', page)
    assert [m for m, _ in srcs] == ["image/png", "image/gif"]
    for (_, b64), name in zip(srcs, ("ramp.png", "anim.gif"), strict=True):
        assert base64.b64decode(b64) == (tmp_path / "figs" / name).read_bytes()
    assert "Figure not found: <code>figs/missing.png</code>" in page
    assert [a for a in re.findall(r'href="#([^"]+)"', page)] == [
        "headline",
        "figures",
        "configuration",
    ]


def test_table_rows_must_match_the_header_and_figures_must_be_images(tmp_path):
    with pytest.raises(ValueError, match="has 1 cells for 2 columns"):
        doc.table(["a", "b"], [[1, 2], [3]])
    with pytest.raises(ValueError, match="not an image type"):
        doc.to_html(
            doc.Document("t", (), (doc.section("s", doc.Figure("x.pdf", "c")),)), str(tmp_path)
        )


def test_write_gives_both_renderings_of_one_document(tmp_path):
    _images(tmp_path)
    md, html = doc.write(_document(), str(tmp_path))
    assert open(md).read() == doc.to_markdown(_document())
    assert open(html).read() == doc.to_html(_document(), str(tmp_path))


def test_the_page_opens_in_a_headless_browser_with_every_image_decoded(tmp_path, chromium):
    sizes = _images(tmp_path)
    _, html = doc.write(_document(), str(tmp_path))
    seen = chromium.probe(html)
    assert seen["errors"] == [] and seen["resources"] == []
    assert seen["title"] == "Run of size"
    assert seen["headings"] == ["Run of size", "Headline", "Figures", "Configuration"]
    images = seen["images"]
    assert [(i["width"], i["height"]) for i in images] == list(sizes.values())
    assert all(i["complete"] and i["src"].startswith("data:image/") for i in images)
    (headline,) = [t for t in seen["tables"] if t["id"] == "headline"]
    assert headline["header"] == ["seed", "CE <nats>"]
    assert headline["rows"] == [["0", "1.1 [1.0, 1.2]"], ["1", "0.9"]]
    png = tmp_path / "screenshot.png"
    chromium.screenshot(html, str(png), 800, 600)
    shot = np.asarray(Image.open(png).convert("RGB"))
    assert shot.shape == (600, 800, 3) and shot.std() > 5  # drawn, not a blank page
