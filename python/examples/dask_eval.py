"""Sharded evaluation with Dask: each task evaluates one shard of the dataset on a worker and
writes its predictions file; the client then scores the files together.

    python python/examples/dask_eval.py DATASET --out preds/ [--shards N] [--workers W]
        [--scheduler tcp://host:8786] [--precision fp32|fp16|int8]

Without --scheduler it starts a LocalCluster of W worker processes (one thread each; each shard
uses `--threads` cores). On a cluster, point --scheduler at a running `dask scheduler` whose
workers have the package installed and see DATASET and --out at the same paths.
"""

import argparse
import json
import pathlib

import pointst3r


def run_shard(dataset, k, n, out, precision, threads):
    """One task: evaluate shard k/n and write its predictions (returns the shard's report)."""
    path = pathlib.Path(out) / f"shard-{k}-of-{n}.npz"
    return pointst3r.evaluate(
        dataset, shard=(k, n), write_predictions=path, precision=precision, threads=threads
    )


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dataset")
    ap.add_argument("--out", required=True, help="folder for the shards' predictions files")
    ap.add_argument("--shards", type=int, default=None, help="default: one per video")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--threads", type=int, default=1, help="cores per shard")
    ap.add_argument("--scheduler", default=None)
    ap.add_argument("--precision", default=None)
    ap.add_argument("--json", default=None, help="write the merged report here")
    a = ap.parse_args()

    from distributed import Client, LocalCluster

    n = a.shards or pointst3r.dataset_len(a.dataset)
    out = pathlib.Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    cluster = None
    if a.scheduler:
        client = Client(a.scheduler)
    else:
        cluster = LocalCluster(n_workers=a.workers, threads_per_worker=1, processes=True)
        client = Client(cluster)
    try:
        futures = [
            client.submit(run_shard, a.dataset, k, n, str(out), a.precision, a.threads,
                          pure=False)
            for k in range(n)
        ]
        for f in futures:
            r = f.result()
            print(f"shard {r['shard']}: {len(r['videos'])} videos done")
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
    files = sorted(out.glob(f"shard-*-of-{n}.npz"))
    report = pointst3r.score(a.dataset, files)
    m = report["mean"]
    print(f"{len(report['videos'])} videos: AJ {100 * m['average_jaccard']:.2f}  "
          f"delta_avg {100 * m['average_pts_within_thresh']:.2f}  "
          f"OA {100 * m['occlusion_accuracy']:.2f}")
    if a.json:
        pathlib.Path(a.json).write_text(json.dumps(report, indent=2))
    return report


if __name__ == "__main__":
    main()
