"""Where the shipped files are found (issue 24, item 16): also outside the project environment."""
from __future__ import annotations

import pytest

from cbc_ros import resources


def test_without_ament_prefix_path_the_source_tree_is_used(monkeypatch):
    """share_dir raised "OSError: Environment variable 'AMENT_PREFIX_PATH' is not set" outside the project
    environment; it now answers None and the files come from the source tree's config/ and meshes/."""
    monkeypatch.delenv("AMENT_PREFIX_PATH", raising=False)
    assert resources.share_dir() is None
    assert resources.config_file("phantom3d.yaml") == resources.SOURCE_ROOT / "config" / "phantom3d.yaml"


def test_a_missing_file_says_where_it_looked_and_what_to_do(monkeypatch):
    monkeypatch.delenv("AMENT_PREFIX_PATH", raising=False)
    with pytest.raises(FileNotFoundError, match=r"no_such.yaml.*AMENT_PREFIX_PATH"):
        resources.config_file("no_such.yaml")
