"""The documentation's links: the README stays short, and every link in the README, the
changelog and ``docs/`` leads somewhere.  A relative link must name a file or folder of the
repository, and its ``#anchor`` a heading of the page it points at, by GitHub's rules for
heading anchors.  Web links are not fetched (the tests run offline); they must be
well-formed.  Links inside fenced code blocks and inline code are not links."""

import re
from pathlib import Path
from urllib.parse import unquote, urlsplit

ROOT = Path(__file__).resolve().parents[1]
README_MAX_LINES = 250

FENCE = re.compile(r"^ {0,3}(`{3,}|~{3,})")
ATX_HEADING = re.compile(r"^ {0,3}(#{1,6})(?:[ \t]+(.*?))?(?:[ \t]+#+)?[ \t]*$")
SETEXT_UNDERLINE = re.compile(r"^ {0,3}(=+|-+)[ \t]*$")
CODE_SPAN = re.compile(r"(`+)(.+?)\1", re.DOTALL)
#: ``[text](target "title")`` and ``![alt](target)``; the text may hold one level of brackets.
INLINE_LINK = re.compile(r"!?\[(?:[^\[\]]|\[[^\[\]]*\])*\]\(\s*(<[^>]*>|[^\s()]*(?:\([^\s()]*\)[^\s()]*)*)"
                         r"(?:\s+(?:\"[^\"]*\"|'[^']*'|\([^()]*\)))?\s*\)")
REFERENCE_DEFINITION = re.compile(r"^ {0,3}\[[^\]]+\]:\s*(<[^>]*>|\S+)")
AUTOLINK = re.compile(r"<((?:https?|mailto):[^\s<>]*)>")
HTML_LINK = re.compile(r"<(?:a|img)\b[^>]*?\b(?:href|src)\s*=\s*[\"']([^\"']*)[\"']", re.IGNORECASE)
WEB_SCHEMES = ("http", "https")


def documentation_pages() -> list[Path]:
    """The pages whose links are checked: the README, the changelog and every page of docs/."""
    pages = [ROOT / "README.md", ROOT / "CHANGELOG.md", *sorted((ROOT / "docs").rglob("*.md"))]
    return [page for page in pages if page.is_file()]


def prose_lines(text: str) -> list[str]:
    """The page's lines with fenced code blocks blanked out (line numbers are kept)."""
    lines, fence = [], None
    for line in text.splitlines():
        match = FENCE.match(line)
        if fence is None and match:
            fence = match.group(1)
            lines.append("")
        elif fence is not None:
            if match and match.group(1)[0] == fence[0] and len(match.group(1)) >= len(fence) \
                    and not line.strip()[len(match.group(1)):].strip():
                fence = None
            lines.append("")
        else:
            lines.append(line)
    return lines


def heading_text(markdown: str) -> str:
    """A heading's text as GitHub renders it: links and images by their text, code without
    its backticks, no emphasis marks."""
    text = re.sub(r"!?\[((?:[^\[\]]|\[[^\[\]]*\])*)\]\([^)]*\)", r"\1", markdown)
    text = CODE_SPAN.sub(lambda m: m.group(2).strip(), text)
    text = re.sub(r"<[^>]+>", "", text)
    return text.replace("*", "").strip()


def slug(heading: str) -> str:
    """GitHub's anchor for a heading: lowercase, punctuation dropped (letters, digits, ``_``,
    ``-`` and spaces kept), each space a hyphen."""
    return re.sub(r"[^\w\- ]", "", heading_text(heading).lower()).replace(" ", "-")


def anchors(text: str) -> set[str]:
    """Every heading anchor of a page, repeated headings numbered ``-1``, ``-2``, … as GitHub
    numbers them."""
    seen: dict[str, int] = {}
    found = set()
    lines = prose_lines(text)
    headings = []
    for i, line in enumerate(lines):
        atx = ATX_HEADING.match(line)
        if atx:
            headings.append(atx.group(2) or "")
        elif SETEXT_UNDERLINE.match(line) and i > 0 and lines[i - 1].strip() \
                and not ATX_HEADING.match(lines[i - 1]) and not lines[i - 1].lstrip().startswith(("|", "-", "*", ">")):
            headings.append(lines[i - 1].strip())
    for heading in headings:
        base = slug(heading)
        count = seen.get(base, 0)
        found.add(base if count == 0 else f"{base}-{count}")
        seen[base] = count + 1
    return found


def link_targets(text: str) -> list[tuple[int, str]]:
    """Every link and image target of a page with its line number, outside code."""
    targets = []
    for number, line in enumerate(prose_lines(text), start=1):
        line = CODE_SPAN.sub("", line)
        definition = REFERENCE_DEFINITION.match(line)
        if definition:
            targets.append((number, definition.group(1)))
            continue
        for pattern in (INLINE_LINK, AUTOLINK, HTML_LINK):
            targets.extend((number, match.group(1)) for match in pattern.finditer(line))
    return [(number, target[1:-1] if target.startswith("<") and target.endswith(">") else target)
            for number, target in targets]


def web_link_problem(target: str) -> str | None:
    """Why a link with a scheme is malformed, or None."""
    parts = urlsplit(target)
    if parts.scheme == "mailto":
        return None if "@" in parts.path else "a mailto link without an address"
    if parts.scheme not in WEB_SCHEMES:
        return f"the scheme {parts.scheme!r} (only http, https and mailto are allowed)"
    if not parts.hostname:
        return "no host name"
    if "." not in parts.hostname and parts.hostname != "localhost":
        return f"the host name {parts.hostname!r} has no domain"
    if any(c.isspace() for c in target):
        return "white space in the address"
    return None


def broken_links(page: Path, root: Path = ROOT) -> list[str]:
    """Every link of ``page`` that leads nowhere, as ``page:line: target (why)``."""
    text = page.read_text(encoding="utf-8")
    problems = []
    for number, target in link_targets(text):
        where = f"{page.relative_to(root)}:{number}: {target}"
        if not target:
            problems.append(f"{where} (an empty link)")
            continue
        if re.match(r"^[A-Za-z][A-Za-z0-9+.-]*:", target):
            why = web_link_problem(target)
            if why:
                problems.append(f"{where} ({why})")
            continue
        path_part, _, fragment = target.partition("#")
        path_part = unquote(path_part.split("?", 1)[0])
        if path_part.startswith("/"):
            linked = (root / path_part.lstrip("/")).resolve()
        elif path_part:
            linked = (page.parent / path_part).resolve()
        else:
            linked = page.resolve()
        if not linked.is_relative_to(root.resolve()):
            problems.append(f"{where} (outside the repository)")
            continue
        if not linked.exists():
            problems.append(f"{where} (no such file or folder)")
            continue
        if fragment and linked.is_file() and linked.suffix.lower() == ".md":
            if unquote(fragment).lower() not in anchors(linked.read_text(encoding="utf-8")):
                problems.append(f"{where} (no heading with the anchor #{fragment} in {linked.name})")
    return problems


def test_readme_is_short():
    lines = len((ROOT / "README.md").read_text(encoding="utf-8").splitlines())
    assert lines <= README_MAX_LINES, f"README.md has {lines} lines; the limit is {README_MAX_LINES}"


def test_the_documentation_exists():
    names = {page.relative_to(ROOT).as_posix() for page in documentation_pages()}
    assert {"README.md", "CHANGELOG.md", "docs/README.md"} <= names
    assert (ROOT / "LICENSE").is_file()


def test_every_link_resolves():
    problems = [problem for page in documentation_pages() for problem in broken_links(page)]
    assert not problems, "Broken links:\n" + "\n".join(problems)


def test_github_anchors():
    text = "# Set up and run\n## The CPU default: `flow_base`\n## What \"noise\" names\n## Units (sim = real)\n" \
           "## π0 on a GPU\n## Measured\n### Measured\n## Measured\n```\n# not a heading\n```\nSetext\n======\n"
    assert anchors(text) == {"set-up-and-run", "the-cpu-default-flow_base", "what-noise-names", "units-sim--real",
                             "π0-on-a-gpu", "measured", "measured-1", "measured-2", "setext"}


def test_a_broken_link_is_found(tmp_path):
    (tmp_path / "docs").mkdir()
    (tmp_path / "docs" / "other.md").write_text("# Other page\n\n## A section\n", encoding="utf-8")
    (tmp_path / "figure.png").write_bytes(b"")
    page = tmp_path / "docs" / "page.md"
    page.write_text(
        "# Page\n\n## Twice\n\n## Twice\n\n"
        "Fine: [other](other.md), [section](other.md#a-section), [here](#twice-1), [up](../figure.png),\n"
        "![figure](../figure.png), [folder](../docs), [web](https://github.com/huggingface/lerobot).\n"
        "`[in code](missing.md)` is no link.\n\n"
        "```bash\n[in a fence](missing.md)\n```\n\n"
        "Broken: [gone](missing.md), [no anchor](other.md#no-such-section), [self](#nowhere),\n"
        "![no image](../missing.png), [bad web](https://), [odd scheme](ftp://example.com/x),\n"
        "[escapes](../../outside.md).\n",
        encoding="utf-8")
    problems = broken_links(page, root=tmp_path)
    found = [problem.split(": ", 1)[1].split(" (")[0] for problem in problems]
    assert found == ["missing.md", "other.md#no-such-section", "#nowhere", "../missing.png", "https://",
                     "ftp://example.com/x", "../../outside.md"], problems
    assert all(problem.startswith("docs/page.md:") for problem in problems)
