"""fleet.launch.options: what the launcher resolves before anything starts."""

from __future__ import annotations

from pathlib import Path

from fleet.launch.options import user_design_cache
from robot_agent.design import DirectoryDesignCache


def test_the_users_design_cache_follows_the_environment() -> None:
    assert user_design_cache({"FLEET_CACHE_DIR": "/x", "XDG_CACHE_HOME": "/y", "HOME": "/h"}) == Path("/x/design")
    assert user_design_cache({"XDG_CACHE_HOME": "/y", "HOME": "/h"}) == Path("/y/rgbrhc-fleet/design")
    assert user_design_cache({"HOME": "/h"}) == Path("/h/.cache/rgbrhc-fleet/design")
    assert user_design_cache({"FLEET_CACHE_DIR": "", "HOME": "/h"}) == Path("/h/.cache/rgbrhc-fleet/design")


def test_a_design_cache_that_cannot_be_written_is_a_miss_not_an_error(tmp_path: Path) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("a file where the cache folder would be")
    cache = DirectoryDesignCache(blocker / "design")
    cache.put("k", b"data")  # a read-only home or a full disk: the next run designs again
    assert cache.get("k") is None
    good = DirectoryDesignCache(tmp_path / "ok")
    good.put("k", b"data")
    assert good.get("k") == b"data"
