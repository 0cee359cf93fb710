"""QueryListDataModule: a list with fewer queries than processes is refused by name."""

from __future__ import annotations

from types import SimpleNamespace

import pytest
from dran_lightning.datamodules.queries import QueryListDataModule

from dran_lightning.io.lists import QueryEntry, write_query_list


def test_fewer_queries_than_processes_is_refused(tmp_path):
    queries = tmp_path / "queries.txt"
    write_query_list(queries, [QueryEntry("q.png", "PINHOLE", 64, 48, (50.0, 50.0, 32.0, 24.0))])
    data = QueryListDataModule(str(queries), str(tmp_path))
    data.trainer = SimpleNamespace(world_size=1)
    data.setup("predict")
    assert len(data.dataset) == 1
    data.trainer = SimpleNamespace(world_size=2)
    with pytest.raises(ValueError, match=r"1 queries for 2 processes.*at most 1 devices"):
        data.setup("predict")
