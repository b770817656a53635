"""The README documents every topic and every executable the package installs."""

from __future__ import annotations

from pathlib import Path
import re

from cip_ros.topics import LOOP_TOPICS, resolve

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / 'README.md').read_text()


def test_every_topic_is_documented() -> None:
    for topic in LOOP_TOPICS:
        assert f'`{resolve(topic)}`' in README, topic.name


def test_every_executable_is_documented() -> None:
    setup = (ROOT / 'setup.py').read_text()
    executables = re.findall(r"^\s+'(\w+)': 'cip_ros\.", setup, flags=re.M)
    assert len(executables) >= 10
    for name in executables:
        assert f'| `{name}` |' in README, name


def test_readme_commands_exist() -> None:
    for line in ('./scripts/run-experiment', './scripts/run-tests'):
        assert line in README
        assert (ROOT / line).is_file()
    assert './scripts/run-tests' in (ROOT / '.ci' / 'run').read_text()
