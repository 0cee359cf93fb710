import os
import subprocess
import sys
import textwrap
from dataclasses import replace
from pathlib import Path

import pytest
import torch

from dran_lightning.localization import matching, native, screen_bounds


@pytest.fixture
def compiled():
    if not native.available():
        pytest.skip("the compiled row passes were not built at install")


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


def screen_problem(dtype, residuals: bool):
    """Rows, cells, a screened block and a bound in the shape of the subspace or bf16 screen."""
    g = torch.Generator().manual_seed(1)
    C, hw = 64, 1500
    q = torch.nn.functional.normalize(torch.randn(hw, C, generator=g), dim=1)
    q[40:44] = q[39]  # exact float32 ties: the first cell wins
    cells = torch.randint(0, hw, (300,), generator=g)
    r = torch.cat(
        [q[cells] + s * torch.randn(300, C, generator=g) for s in (0.05, 0.5, 4.0)]
        + [q[39].repeat(10, 1)]
    )
    exact_slack = 2 * screen_bounds.float32_error_bound(C) * r.norm(dim=1)
    if residuals:  # any values stand in for the residuals: the passes only read them
        row = 0.02 * torch.rand(len(r), generator=g) * r.norm(dim=1)
        cell = 0.5 * torch.rand(hw, generator=g)
        sim = (r @ q.T + (2 * torch.rand(len(r), hw, generator=g) - 1) * row[:, None] * cell).to(
            dtype
        )
        rounding = 2**-8 * (r.norm(dim=1) + row) if dtype == torch.bfloat16 else 1e-6
        bound = screen_bounds.ScreenBound(exact_slack + rounding, exact_slack, row, cell)
    else:
        sim = (r.to(dtype) @ q.to(dtype).T).to(dtype)
        slack = screen_bounds.screen_error_bound(C) * r.norm(dim=1)
        bound = screen_bounds.ScreenBound(slack, exact_slack)
    return r, q, sim, bound


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
@pytest.mark.parametrize("residuals", [False, True])
def test_screen_rows_equal_the_torch_screen(compiled, dtype, residuals):
    r, q, sim, bound = screen_problem(dtype, residuals)
    test = matching.RatioTest(6, 0.81)
    best, cell, passed, undecided = native.screen_rows(r, sim, q, bound, test)
    scratch = [torch.empty(sim.shape), torch.empty(sim.shape), torch.empty(sim.shape, dtype=bool)]
    expected = matching._decide_torch(r, sim, q, bound, test, scratch)
    assert torch.equal(passed, expected.passed) and torch.equal(undecided, expected.undecided)
    assert 0 < passed.float().mean() < 1 and undecided.any()
    assert torch.equal(cell[passed], expected.cell[passed])
    torch.testing.assert_close(best, expected.best)
    assert cell[-10:].eq(39).all()
    # the best cell of a passing row is its float32 maximum among all cells
    assert torch.equal(cell[passed], (r @ q.T)[passed].argmax(dim=1))


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
@pytest.mark.parametrize("residuals", [False, True])
def test_screen_rows_resolve_what_the_bound_leaves(compiled, dtype, residuals, monkeypatch):
    """With ``resolve`` the rows the bound cannot decide get the float32 product's decisions, its
    maximum and first best cell, on threads of several groups of waiting rows each."""
    monkeypatch.setattr(torch, "get_num_threads", lambda: 3)
    r, q, sim, bound = screen_problem(dtype, residuals)
    r, sim = r.repeat(3, 1), sim.repeat(3, 1)  # enough rows for several groups per thread
    residual = None if bound.row_residual is None else 4 * bound.row_residual.repeat(3)
    bound = replace(  # looser: more rows left undecided
        bound, slack=4 * bound.slack.repeat(3), exact_slack=bound.exact_slack.repeat(3),
        row_residual=residual,
    )  # fmt: skip
    test = matching.RatioTest(6, 0.81)
    left = native.screen_rows(r, sim, q, bound, test)[3]
    best, cell, passed, undecided = native.screen_rows(r, sim, q, bound, test, resolve=True)
    exact = matching.match_exact(r, q, test, 2**20)
    assert left.sum() > 3 * 128 and not undecided.any()  # a full group and a rest per thread
    assert torch.equal(passed, exact.passed)
    assert 0.1 < passed[left].float().mean() < 0.9
    decided = passed | left  # a failing row the screen decided keeps its screened peak
    assert torch.equal(cell[decided], exact.cell[decided])
    torch.testing.assert_close(best[decided], exact.best[decided])


KERNEL_RUN = """
import sys, torch
from dran_lightning.localization import matching, native
r, q, sim, bound = torch.load(sys.argv[1], weights_only=False)
test = matching.RatioTest(6, 0.81)
out = native.screen_rows(r, sim, q, bound, test, resolve=True)
out += native.bf16_rows(sim.bfloat16(), 6, 0.81)
torch.save((native.isa(), out), sys.argv[2])
"""


def test_every_isa_takes_the_same_decisions(compiled, tmp_path):
    """The row functions compiled for AVX-512, AVX2 and the baseline give the same bits (the
    summation order is written out, no contraction): ``ATEN_CPU_CAPABILITY`` picks the kernels
    of a process as it picks torch's."""
    problem = screen_problem(torch.bfloat16, residuals=True)
    r, q, sim, bound = problem
    bound = replace(bound, slack=4 * bound.slack)  # undecided rows for the resolution
    torch.save((r, q, sim, bound), tmp_path / "problem.pt")
    runs = {}
    for capability in ("default", "avx2", None):
        env = dict(os.environ)  # None: this process's choice
        if capability:
            env["ATEN_CPU_CAPABILITY"] = capability
        out = tmp_path / f"{capability}.pt"
        run = subprocess.run(
            [sys.executable, "-c", KERNEL_RUN, str(tmp_path / "problem.pt"), str(out)],
            env=env, capture_output=True, text=True, timeout=300,
        )  # fmt: skip
        assert run.returncode == 0, run.stderr
        runs[capability] = torch.load(out, weights_only=False)
    assert runs["default"][0] == "baseline"
    assert runs["avx2"][0] in ("avx2", "baseline")  # what the CPU has, at most AVX2
    assert runs[None][0] == native.isa()
    _, reference = runs["default"]
    assert reference[3].sum() == 0 and 0 < reference[2].float().mean() < 1
    for isa, out in runs.values():
        assert all(torch.equal(a, b) for a, b in zip(out, reference)), isa


def test_shapes_are_checked_before_the_c_code(compiled):
    r, q, sim, bound = screen_problem(torch.float32, residuals=True)
    test = matching.RatioTest(6, 0.81)
    cases = {
        "points must be": (r[:-1], sim, q, bound),  # one row short
        "cells must be": (r, sim, q[:, :32], bound),  # other channels
        "bound.cell_residual": (r, sim, q, replace(bound, cell_residual=bound.cell_residual[1:])),
        "contiguous rows": (r, sim, q.T.contiguous().T, bound),
        "both residuals": (r, sim, q, replace(bound, cell_residual=None)),
        "cannot read this block": (r, sim.T, q, bound),
    }
    for message, args in cases.items():
        with pytest.raises(ValueError, match=message):
            native.screen_rows(*args, test)
    with pytest.raises(ValueError, match="float32"):
        native.screen_rows(r.double(), sim, q, bound, test)
    with pytest.raises(ValueError, match="k >= 1"):
        native.screen_rows(r, sim, q, bound, matching.RatioTest(0, 0.81))
    with pytest.raises(ValueError, match="reads a bfloat16 block"):
        native.bf16_rows(sim, 1, 0.81)


def test_native_is_optional_and_can_be_disabled(monkeypatch):
    assert native.usable(torch.zeros(2, 3)) == native.available()
    assert not native.usable(torch.zeros(3, 2).T)  # strided rows
    assert not native.usable(torch.zeros(2, 3, dtype=torch.float64))
    monkeypatch.setenv(native.NATIVE_ENV, "0")
    assert not native.available() and not native.usable(torch.zeros(2, 3, dtype=torch.bfloat16))
    assert "torch row passes" in native.status()
    monkeypatch.setattr(native, "_rowpass", None)
    monkeypatch.delenv(native.NATIVE_ENV)
    assert not native.available() and "not built at install" in native.status()


def test_the_extension_lives_in_the_package(compiled):
    module = Path(native._rowpass.__file__).resolve()
    assert module.parent == Path(native.__file__).resolve().parent
    assert module.name.startswith("_rowpass.")


QUERY = """
import torch
from dran_lightning.localization import match_sparse_to_dense, native
g = torch.Generator().manual_seed(0)
q = torch.nn.functional.normalize(torch.randn(512, 12, 16, generator=g), dim=0)
ref = q.flatten(1).T[:100] + 0.05 * torch.randn(100, 512, generator=g)
for screen in ("none", "bfloat16", "subspace", "subspace_bf16"):
    match_sparse_to_dense(ref[None], q, factor=0.1, center=True, screen=screen)
match_sparse_to_dense(ref[None], q, factor=0.1, compute_dtype=torch.bfloat16)
print(native.status())
print(open("/proc/self/maps").read())
"""


def test_a_query_compiles_nothing_and_loads_nothing_from_caches(tmp_path):
    """With compilers on the path that record every call, and shared libraries (with a
    constructor that leaves a mark) in every cache directory the old loader read, a query runs
    no compiler and maps none of those files."""
    bin_dir, marks = tmp_path / "bin", tmp_path / "marks"
    bin_dir.mkdir()
    marks.mkdir()
    for name in ("cc", "gcc", "clang", "c99", "ld"):
        tool = bin_dir / name
        tool.write_text(f"#!/bin/sh\ntouch {marks}/{name}-called\nexit 1\n")
        tool.chmod(0o755)
    home, cache = tmp_path / "home", tmp_path / "xdg"
    planted = []
    library = _library_with_constructor(tmp_path, marks / "loaded")
    for folder in (home / ".cache" / "dran_lightning", cache / "dran_lightning"):
        folder.mkdir(parents=True)
        for name in ("rowpass.so", "rowpass-0123456789abcdef.so", "_rowpass.so"):
            path = folder / name
            path.write_bytes(library.read_bytes() if library else b"\x7fELF not a library")
            planted.append(path)
    env = {
        **os.environ,
        "PATH": f"{bin_dir}:{os.path.dirname(sys.executable)}",
        "CC": str(bin_dir / "cc"),
        "HOME": str(home),
        "XDG_CACHE_HOME": str(cache),
    }
    run = subprocess.run(
        [sys.executable, "-c", QUERY], env=env, capture_output=True, text=True, timeout=300
    )
    assert run.returncode == 0, run.stderr
    assert list(marks.iterdir()) == []  # no compiler ran, no planted library was loaded
    assert not any(str(path) in run.stdout for path in planted)
    if native.available():
        assert run.stdout.startswith("compiled row passes")


def _library_with_constructor(folder: Path, mark: Path) -> Path | None:
    """A shared library that creates ``mark`` when loaded (None without a C compiler)."""
    source = folder / "mark.c"
    source.write_text(
        textwrap.dedent(f"""
        #include <stdio.h>
        __attribute__((constructor)) static void mark(void) {{
            FILE *f = fopen("{mark}", "w");
            if (f) fclose(f);
        }}
        """)
    )
    target = folder / "mark.so"
    for compiler in ("cc", "gcc"):
        try:
            done = subprocess.run(
                [compiler, "-shared", "-fPIC", str(source), "-o", str(target)],
                capture_output=True,
                timeout=60,
            )
        except (OSError, subprocess.SubprocessError):
            continue
        if done.returncode == 0:
            return target
    return None
