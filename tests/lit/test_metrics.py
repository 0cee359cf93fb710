"""The validation metrics: values over every sample, and the same value on every DDP rank."""

import os
import socket

import torch
import torch.distributed as dist
import torch.multiprocessing as mp

from dran_lightning.lit.losses import PoseErrors, pose_recall, recall_at_k
from dran_lightning.lit.metrics import PlaceRecall, PoseErrorSummary

THRESHOLDS = [(1.0, 0.01), (5.0, 0.1)]


def retrieval_data(seed=0):
    g = torch.Generator().manual_seed(seed)
    db_place = torch.arange(12) % 6
    centres = torch.nn.functional.normalize(torch.randn(6, 8, generator=g), dim=-1)
    noise = 0.6 * torch.randn(12, 8, generator=g)
    db = torch.nn.functional.normalize(centres[db_place] + noise, dim=-1)
    query_place = torch.tensor([0, 1, 2, 3, 4, 5, 0, 3])
    query = torch.nn.functional.normalize(
        centres[query_place] + 0.6 * torch.randn(8, 8, generator=g), dim=-1
    )
    return query, query_place, db, db_place


def pose_data(seed=0):
    g = torch.Generator().manual_seed(seed)
    return {
        "R_error": 4 * torch.rand(10, generator=g),
        "t_error": 0.08 * torch.rand(10, generator=g),
        "reproj_px": 10 * torch.rand(10, generator=g),
    }


def test_place_recall_over_batches_equals_the_whole_set():
    query, query_place, db, db_place = retrieval_data()
    metric = PlaceRecall((1, 3))
    for part in (slice(0, 5), slice(5, 8)):
        rows = slice(part.start * 12 // 8, part.stop * 12 // 8)
        metric.update(query[part], query_place[part], db[rows], db_place[rows])
    got = metric.compute()
    for k in (1, 3):
        assert torch.equal(got[k], recall_at_k(query, db, query_place, db_place, k))
    assert 0 < float(got[1]) < float(got[3]) <= 1  # the data is neither trivial nor hopeless


def test_pose_summary_medians_and_recall():
    values = pose_data()
    metric = PoseErrorSummary(["reproj_px"], THRESHOLDS)
    metric.update({k: v[:4] for k, v in values.items()})
    metric.update({k: v[4:] for k, v in values.items()})
    got = metric.compute()
    assert torch.equal(got["median/reproj_px"], values["reproj_px"].median())
    assert torch.equal(got["median/R_error"], values["R_error"].median())
    recall = pose_recall(PoseErrors(values["R_error"], values["t_error"]), THRESHOLDS)
    assert torch.equal(got["recall/1deg_0.01"], recall[(1.0, 0.01)])
    assert torch.equal(got["recall/5deg_0.1"], recall[(5.0, 0.1)])


def _rank(rank: int, port: int, queue) -> None:
    dist.init_process_group("gloo", init_method=f"tcp://127.0.0.1:{port}", rank=rank, world_size=2)
    query, query_place, db, db_place = retrieval_data()
    recall = PlaceRecall((1, 3))
    recall.update(query[rank::2], query_place[rank::2], db[rank::2], db_place[rank::2])
    values = pose_data()
    summary = PoseErrorSummary(["reproj_px"], THRESHOLDS)
    summary.update({k: v[rank::2] for k, v in values.items()})
    queue.put((rank, {k: float(v) for k, v in recall.compute().items()},
               {k: float(v) for k, v in summary.compute().items()}))  # fmt: skip
    dist.barrier()
    dist.destroy_process_group()


def test_every_rank_reports_the_metrics_of_all_samples():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    context = mp.get_context("spawn")
    queue = context.Queue()
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    processes = [context.Process(target=_rank, args=(r, port, queue)) for r in range(2)]
    for p in processes:
        p.start()
    reports = [queue.get(timeout=120) for _ in processes]
    for p in processes:
        p.join(timeout=60)
        assert p.exitcode == 0
    query, query_place, db, db_place = retrieval_data()
    expected = {k: float(recall_at_k(query, db, query_place, db_place, k)) for k in (1, 3)}
    values = pose_data()
    single = PoseErrorSummary(["reproj_px"], THRESHOLDS)
    single.update(values)
    summary = {k: float(v) for k, v in single.compute().items()}
    for _, recall, pose_summary in reports:
        assert recall == expected
        assert pose_summary == summary
