"""The docs agree with the code: the configuration reference is CotConfig's, the README's test command is
CI's, and every command the README shows names tools, configs and fields that exist."""

import dataclasses
import re
from pathlib import Path

from lerobot_cot.policy.config_reference import BEGIN, END, field_descriptions, own_fields, render

ROOT = Path(__file__).resolve().parents[1]


def test_config_reference_is_generated_from_cotconfig():
    page = (ROOT / "docs" / "configuration.md").read_text()
    assert page.count(BEGIN) == 1 and page.count(END) == 1, "docs/configuration.md: one generated block"
    block = page[page.index(BEGIN) : page.index(END) + len(END)]
    assert block == render(), "docs/configuration.md is stale: paste `python -m lerobot_cot.policy.config_reference`"


def test_every_field_is_documented():
    docs = field_descriptions()
    missing = [f.name for f in own_fields() if not docs.get(f.name)]
    assert not missing, f"CotConfig fields without a docstring entry: {missing}"


def test_ci_runs_the_readme_test_command():
    readme = (ROOT / "README.md").read_text()
    ci = (ROOT / ".ci" / "run").read_text()
    cmd = re.search(r"Run the tests.*?```bash\n(.+?)\n```", readme, re.S).group(1).strip()
    assert cmd == "bash tests/run.sh"
    assert any(line.strip().endswith(cmd) for line in ci.splitlines() if not line.startswith("#"))


def test_defaults_are_the_papers_simulation_settings():
    from lerobot_cot.policy.configuration_cot import CotConfig, default_sampler

    d = {f.name: f.default for f in dataclasses.fields(CotConfig) if f.default is not dataclasses.MISSING}
    assert (d["n_obs_steps"], d["horizon"], d["n_action_steps"]) == (2, 16, 8)
    assert (d["coupling"], d["num_clusters"], d["pca_components"]) == ("cot", 64, 100)
    assert d["crop_shape"] == (76, 76)
    # the sampler fields default to None, resolved per training: the paper's midpoint 2 for a flow
    assert default_sampler(d["time_sampling"], d["solver"], d["num_inference_steps"]) == ("midpoint", 2)
    assert (
        d["down_dims"] == (512, 1024, 2048)
        and d["use_group_norm"]
        and d["pretrained_backbone_weights"] is None
    )


def _readme_commands() -> list[str]:
    readme = (ROOT / "README.md").read_text()
    blocks = re.findall(r"```bash\n(.+?)```", readme, re.S)
    return [c.strip() for c in "\n".join(blocks).replace("\\\n", " ").split("\n") if c.strip()]


def test_readme_commands_name_what_exists():
    import shutil

    from lerobot.configs.policies import PreTrainedConfig

    from lerobot_cot.policy.configuration_cot import CotConfig

    fields = {f.name for f in dataclasses.fields(CotConfig)} | {f.name for f in dataclasses.fields(PreTrainedConfig)}
    fields |= {"type", "path"}  # draccus choice and checkpoint path, not dataclass fields
    commands = _readme_commands()
    assert any(c.startswith("lerobot-train --policy.type=cot") for c in commands)
    for cmd in commands:
        tool = cmd.split()[0]
        if tool.startswith("lerobot-"):
            assert shutil.which(tool), f"README runs {tool}, which is not installed"
        for path in re.findall(r"--config_path=(\S+)", cmd) + re.findall(r"\b(examples/\S+\.sh)", cmd):
            assert (ROOT / path).is_file(), f"README names {path}, which does not exist"
        for field in re.findall(r"--policy\.([a-z_]+)=", cmd):
            assert field in fields, f"README sets --policy.{field}, which is no CotConfig field"


_LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)\)")
_HEADING = re.compile(r"^(#{1,6})\s+(.+?)\s*#*\s*$")
_FIGURE = re.compile(r"\d[\d,]*(?:\.\d+)? ± \d+(?:\.\d+)?")


def _doc_files(root: Path) -> list[Path]:
    files = [root / "README.md", *sorted((root / "docs").glob("*.md")), *sorted((root / "benchmarks").rglob("*.md"))]
    return [f for f in files if f.is_file() and ".venv" not in f.relative_to(root).parts]


def _prose_lines(text: str) -> list[str]:
    """The lines outside fenced code blocks, with inline code spans removed."""
    lines, fence = [], False
    for line in text.splitlines():
        if line.lstrip().startswith("```"):
            fence = not fence
            continue
        if not fence:
            lines.append(re.sub(r"`[^`]*`", "", line))
    return lines


def _slug(heading: str) -> str:
    """GitHub's anchor for a heading: lowercase, characters other than letters, digits, spaces, hyphens and
    underscores dropped, spaces to hyphens (a link in the heading counts with its text only)."""
    text = re.sub(r"!?\[([^\]]*)\]\([^)]*\)", r"\1", heading).strip().lower()
    return re.sub(r"[^\w\- ]", "", text).replace(" ", "-")


def _anchors(path: Path) -> set[str]:
    seen: dict[str, int] = {}
    anchors = set()
    fence = False
    for line in path.read_text().splitlines():
        if line.lstrip().startswith("```"):
            fence = not fence
        m = None if fence else _HEADING.match(line)
        if m:
            slug = _slug(m.group(2))
            n = seen.get(slug, 0)
            seen[slug] = n + 1
            anchors.add(slug if n == 0 else f"{slug}-{n}")  # GitHub numbers repeated headings
    return anchors


def _broken_links(root: Path) -> list[str]:
    broken = []
    for doc in _doc_files(root):
        for line in _prose_lines(doc.read_text()):
            for target in _LINK.findall(line):
                if re.match(r"[a-z][a-z0-9+.-]*:", target):  # http:, https:, mailto:
                    continue
                path, _, anchor = target.partition("#")
                dest = (doc.parent / path).resolve() if path else doc
                where = f"{doc.relative_to(root)}: ({target})"
                if not dest.exists():
                    broken.append(f"{where}: no such file")
                elif anchor and dest.suffix == ".md" and anchor not in _anchors(dest):
                    broken.append(f"{where}: no heading #{anchor} in {dest.relative_to(root)}")
    return broken


def test_relative_links_resolve():
    """Every relative link and image in README.md, docs/ and benchmarks/ names a file that exists, and
    every #anchor a heading of the file it points into."""
    broken = _broken_links(ROOT)
    assert not broken, "broken links:\n" + "\n".join(broken)


def test_readmes_stay_short():
    readme = (ROOT / "README.md").read_text().splitlines()
    bench = (ROOT / "benchmarks" / "README.md").read_text().splitlines()
    assert len(readme) <= 150, f"README.md has {len(readme)} lines; move details to docs/"
    assert len(bench) <= 250, f"benchmarks/README.md has {len(bench)} lines; sections go to results/<name>/README.md"


def _advice_rows(root: Path) -> list[str]:
    readme = (root / "README.md").read_text()
    section = readme.split("## Which coupling and objective", 1)[1].split("\n## ", 1)[0]
    rows = [line for line in section.splitlines() if line.startswith("|")]
    return rows[2:]  # below the header and its separator


def _unsourced_figures(root: Path) -> list[str]:
    """The advice table's figures that its row's linked README and the benchmarks' Summary do not report.
    Figures quoted together (`0.98 ± 0.00 (0.18 ± 0.15)`) must stand together in one table cell (or one line
    of prose) of the source."""
    bench = (root / "benchmarks" / "README.md").read_text()
    summary = bench.split("## Summary", 1)[1].split("\n## ", 1)[0]
    rows = _advice_rows(root)
    if not rows:
        return ["README.md: no advice table under 'Which coupling and objective'"]
    problems = []
    for row in rows:
        links = [t for t in _LINK.findall(row) if not re.match(r"[a-z]+:", t)]
        if not links or not _FIGURE.search(row):
            problems.append(f"row without a link or a figure: {row[:80]}")
            continue
        linked = root / links[0].partition("#")[0]
        if not linked.is_file():
            problems.append(f"row links to {links[0]}, which does not exist")
            continue
        lines = linked.read_text().splitlines() + summary.splitlines()
        source = [unit for line in lines for unit in (line.split("|") if line.startswith("|") else [line])]
        for cell in row.strip("|").split("|"):
            for quote in re.split(r";|, ", cell):
                figures = _FIGURE.findall(quote)
                pats = [re.compile(r"(?<![\d.])" + re.escape(f) + r"(?!\d)") for f in figures]
                if figures and not any(all(p.search(unit) for p in pats) for unit in source):
                    problems.append(f"{quote.strip()!r} is neither in {links[0]} nor in benchmarks/README.md's Summary")
    return problems


def test_advice_figures_come_from_the_benchmarks():
    """Each figure of the README's advice table (`0.740 ± 0.017`) is the one its row's benchmark README (or
    the benchmarks' Summary table) reports, verbatim."""
    problems = _unsourced_figures(ROOT)
    assert not problems, "\n".join(problems)
