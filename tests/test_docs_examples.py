"""Every ```python block of README.md and docs/**/*.md runs, so an example that stops
working fails the suite.

Each page's blocks run in order in one namespace (a module of its own), as a reader runs
them top to bottom, with JAX's default dtype and rank promotion (what a user has; the
suite's conftest makes them strict) and float64 on (each page turns it on itself where it
needs it). Nothing is skipped. The run lengths are shortened instead: a page writes each
one on a line of its own, `NAME = value`, for a NAME of `SHORT` (`T1`, the horizon;
`STEPS`, tuning steps; `N`, Monte-Carlo samples; `BATCH`, samples per tuning step;
`CACHE`, a cache directory, kept inside the test's temporary directory), and the test
replaces that line's value by `SHORT`'s. The environment, JAX's compilation-cache
setting and gdsmc's program cache are put back after each page.
"""

import os
import pathlib
import re
import sys
import types

import jax
import pytest
from jax.experimental.compilation_cache import compilation_cache

from gdsmc import programs

ROOT = pathlib.Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").rglob("*.md"))]
SHORT = {"T1": "0.3", "STEPS": "2", "N": "4", "BATCH": "2", "CACHE": "'cache'"}

_FENCE = re.compile(r"^```python[ \t]*\n(.*?)^```[ \t]*$", re.M | re.S)
_RUN_LENGTH = re.compile(rf"^({'|'.join(SHORT)})[ \t]*=[^\n]*$", re.M)


def python_blocks(text: str) -> list[str]:
    """The ```python blocks of a markdown page, in order."""
    return _FENCE.findall(text)


def shortened(code: str) -> str:
    """`code` with each run-length line `NAME = ...` of `SHORT` set to its short value."""
    return _RUN_LENGTH.sub(lambda m: f"{m.group(1)} = {SHORT[m.group(1)]}", code)


def test_the_collector_reads_blocks_and_shortens_run_lengths():
    page = (
        "text\n```python\nT1 = 10.0  # [s]\nx = T1\n```\n```bash\nls\n```\n```python\ny = 1\n```\n"
    )
    blocks = python_blocks(page)
    assert blocks == ["T1 = 10.0  # [s]\nx = T1\n", "y = 1\n"]
    assert shortened(blocks[0]) == f"T1 = {SHORT['T1']}\nx = T1\n"
    assert shortened("NT1 = 3\n  T1 = 3\n") == "NT1 = 3\n  T1 = 3\n"  # whole top-level names only


EXAMPLES = [p for p in PAGES if python_blocks(p.read_text())]


def test_the_readme_and_docs_have_examples():
    assert ROOT / "README.md" in EXAMPLES and len(EXAMPLES) >= 4


@pytest.fixture
def isolated_page(tmp_path, monkeypatch):
    """Run in tmp_path; put back os.environ, the compilation-cache dir and the program cache."""
    environ = dict(os.environ)
    cache_dir = jax.config.jax_compilation_cache_dir
    monkeypatch.chdir(tmp_path)
    yield
    programs.disable_program_cache()
    jax.config.update("jax_compilation_cache_dir", cache_dir)
    # JAX keeps using a persistent cache once it has been used, whatever the directory
    # setting says after: without the reset every later compile in this process would
    # still be written to the page's directory.
    compilation_cache.reset_cache()
    os.environ.clear()
    os.environ.update(environ)


@pytest.mark.parametrize("page", EXAMPLES, ids=lambda p: str(p.relative_to(ROOT)))
def test_page_examples_run(page, isolated_page):
    name = "docs_example_" + re.sub(r"\W", "_", str(page.relative_to(ROOT)))
    module = types.ModuleType(name)  # classes defined on the page get a real module
    sys.modules[name] = module
    try:
        with jax.numpy_dtype_promotion("standard"), jax.numpy_rank_promotion("allow"):
            for i, code in enumerate(python_blocks(page.read_text())):
                exec(compile(shortened(code), f"{page.name}[block {i + 1}]", "exec"), vars(module))
    finally:
        del sys.modules[name]
