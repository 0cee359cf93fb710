import logging

import pytest
import torch

from dran_lightning.localization import matching, native


@pytest.fixture
def fresh_library():
    """library() rebuilt under the test's environment, and again after it."""
    native.library.cache_clear()
    yield native.library
    native.library.cache_clear()


@pytest.fixture
def compiled():
    if native.library() is None:
        pytest.skip("no C compiler: the compiled row passes are unavailable")


def torch_bf16_rows(sim, k, ratio2):
    values = sim.float()
    best, cell = values.max(dim=1)
    return best, cell, (values > ratio2 * best[:, None]).sum(dim=1) < k


@pytest.mark.parametrize("threads", [1, 3])
def test_bf16_rows_equal_the_torch_passes(compiled, threads, monkeypatch):
    monkeypatch.setattr(torch, "get_num_threads", lambda: threads)
    g = torch.Generator().manual_seed(0)
    cols, k = 1000, 7  # not a multiple of the 64-cell step
    wide = (torch.randn(40, cols + 24, generator=g) * 0.3).bfloat16()
    sim = wide[:, 5 : 5 + cols]  # rows with a stride of their own
    sim[0] = torch.randint(-3, 4, (cols,), generator=g).bfloat16() / 4  # many exact ties
    sim[1] = -1.0
    sim[1, [10, 700]] = -0.25  # negative peak, tied: the first wins
    sim[2] = -0.5
    sim[2, 3], sim[2, 900] = -0.0, 0.0  # -0 and +0 tie as in float
    sim[3] = 0.1
    sim[3, 999] = 1.0  # the peak in the tail after the last full step
    for row, above in ((4, k - 2), (5, k - 1)):  # with the peak: k - 1 above pass, k fail
        sim[row] = 0.0
        sim[row, 50] = 1.0
        sim[row, 100 : 100 + above] = 0.8125  # > 0.81
        sim[row, 300:400] = 0.80859375  # the largest bf16 below 0.81: never counted
    best, cell, passed = native.bf16_rows(sim, k, 0.81)
    expected = torch_bf16_rows(sim, k, 0.81)
    assert torch.equal(best, expected[0]) and torch.equal(cell, expected[1])
    assert torch.equal(passed, expected[2])
    assert cell[:4].tolist()[1:] == [10, 3, 999]
    assert passed[4] and not passed[5]
    assert 0 < passed.float().mean() < 1


def test_bf16_rows_of_tiny_rows(compiled):
    sim = torch.tensor([[0.5], [-2.0]]).bfloat16()
    best, cell, passed = native.bf16_rows(sim, 1, 0.81)
    assert best.tolist() == [0.5, -2.0] and cell.tolist() == [0, 0]
    # a positive peak is above ratio2 * best itself (k = 1 fails), a negative one below it
    assert passed.tolist() == [False, True]
    assert [len(x) for x in native.bf16_rows(sim[:0], 1, 0.81)] == [0, 0, 0]


def test_screen_rows_equal_the_torch_screen(compiled):
    g = torch.Generator().manual_seed(1)
    C, hw = 64, 1500
    q = torch.nn.functional.normalize(torch.randn(hw, C, generator=g), dim=1)
    q[40:44] = q[39]  # exact float32 ties: the first cell wins
    cells = torch.randint(0, hw, (300,), generator=g)
    r = torch.cat(
        [q[cells] + s * torch.randn(300, C, generator=g) for s in (0.05, 0.5, 4.0)]
        + [q[39].repeat(10, 1)]
    )
    sim = r.bfloat16() @ q.bfloat16().T
    err = matching.screen_error_bound(C) * r.norm(dim=1) * q.norm(dim=1).max()
    k, ratio2 = 6, 0.81
    best, cell, passed, undecided = native.screen_rows(r, sim, q, err, k, ratio2)
    buffer = torch.empty(len(r), hw)
    expected = matching._screened_rows(r, sim, q, err, k, ratio2, buffer)
    assert torch.equal(passed, expected[2]) and torch.equal(undecided, expected[3])
    assert 0 < passed.float().mean() < 1 and undecided.any()
    assert torch.equal(cell[passed], expected[1][passed])
    torch.testing.assert_close(best, expected[0])
    assert cell[-10:].eq(39).all()
    # the best cell of a passing row is its float32 maximum among all cells
    exact = r @ q.T
    assert torch.equal(cell[passed], exact[passed].argmax(dim=1))
    with pytest.raises(ValueError, match="float32 rows"):
        native.screen_rows(r.double(), sim, q, err, k, ratio2)


def test_library_is_built_once_per_cache_and_optional(fresh_library, tmp_path, monkeypatch, caplog):
    if native.shutil.which("cc") is None and native.shutil.which("gcc") is None:
        pytest.skip("no C compiler")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    monkeypatch.delenv("CC", raising=False)
    assert fresh_library() is not None
    built = list((tmp_path / "dran_lightning").iterdir())
    assert len(built) == 1 and built[0].name.startswith("rowpass-")  # no temporary left
    assert native.usable(torch.zeros(2, 3, dtype=torch.bfloat16))
    assert not native.usable(torch.zeros(2, 3))  # float32: matching's own passes
    assert not native.usable(torch.zeros(3, 2, dtype=torch.bfloat16).T)  # strided rows

    fresh_library.cache_clear()  # a damaged cache file (never loaded: see _compile) is rebuilt
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "damaged"))
    damaged = native.built_path(native.shutil.which("cc") or native.shutil.which("gcc"))
    damaged.parent.mkdir(parents=True)
    damaged.write_bytes(b"not a shared library")
    assert fresh_library() is not None and damaged.read_bytes().startswith(b"\x7fELF")

    fresh_library.cache_clear()
    monkeypatch.setenv("DRAN_NATIVE", "0")
    assert fresh_library() is None
    assert not native.usable(torch.zeros(2, 3, dtype=torch.bfloat16))

    fresh_library.cache_clear()
    monkeypatch.setenv("DRAN_NATIVE", "1")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "other"))
    monkeypatch.setenv("CC", "false")  # a compiler that always fails
    with caplog.at_level(logging.WARNING, logger=native.__name__):
        assert fresh_library() is None
    assert "torch passes" in caplog.text
    assert not list((tmp_path / "other" / "dran_lightning").iterdir())
