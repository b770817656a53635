"""The documentation describes the code as it is: generated pages fresh, links alive."""

from __future__ import annotations

from pathlib import Path
import re

import pytest

from cip_ros.tools.programs import PROGRAMS
from cip_ros.tools.reference import PAGES, stale

ROOT = Path(__file__).resolve().parents[2]
README = (ROOT / 'README.md').read_text()
README_MAX_BYTES = 10 * 1024
LINK = re.compile(r'\]\(([^)#\s]+)(?:#[^)]*)?\)')


def test_generated_pages_match_the_code() -> None:
    assert stale() == [], 'run `reference` (cip_ros.tools.reference) and commit the result'
    assert set(PAGES) == {'docs/parameters.md', 'docs/topics.md', 'config/cip_ros.yaml',
                          'config/sros2_policy.xml', 'layouts/cip_ros.xml',
                          'layouts/cip_ros.foxglove.json'}


def test_readme_is_a_newcomers_page() -> None:
    assert len(README.encode()) <= README_MAX_BYTES


def test_every_executable_is_in_the_readme() -> None:
    executables = list(PROGRAMS)
    assert len(executables) >= 12
    for name in executables:
        assert f'| `{name}` |' in README, name


def test_readme_commands_exist() -> None:
    for line in ('./scripts/run-experiment', './scripts/run-tests'):
        assert line in README
        assert (ROOT / line).is_file()
    assert './scripts/run-tests' in (ROOT / '.ci' / 'run').read_text()


@pytest.mark.parametrize('page', sorted(p.relative_to(ROOT).as_posix() for p in [
    ROOT / 'README.md', *(ROOT / 'docs').glob('*.md'), *(ROOT / 'firmware').glob('*.md')]))
def test_links_point_to_files_that_exist(page: str) -> None:
    path = ROOT / page
    for target in LINK.findall(path.read_text()):
        if target.startswith(('http://', 'https://', 'mailto:')):
            continue
        assert (path.parent / target).exists(), f'{page} links to {target}, which does not exist'
