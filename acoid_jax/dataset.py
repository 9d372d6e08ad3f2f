"""``python -m acoid_jax.dataset``: build (or reuse) a pair dataset without training.

From a scenario (the runs of ``data.train_seeds`` / ``val_seeds`` / ``test_seeds`` are
simulated in ``sim.workers`` parallel SUMO processes where their logs are missing):

    python -m acoid_jax.dataset --sim.scenario normal-2 --sim.seconds 60 \\
        --data.train_seeds 0,1,2,3,4,5,6,7 --data.val_seeds 8 --data.test_seeds 9

or from logs already on disk (every split optional but train):

    python -m acoid_jax.dataset --train a.mcap b.mcap --val c.mcap --test d.mcap --name mine

The dataset lands in ``data.cache``/<name>-<hash>, the hash over the logs' content and
the data config; a second call with the same inputs reuses it (nothing is rebuilt).
Prints the folder and the per-split counts; ``--json`` prints the manifest instead.
Every experiment and ``train --data DIR`` reads such a folder.

Splits are written uncompressed and load memory-mapped. A folder built before that
(compressed splits, loaded whole into RAM) is rewritten in place, its manifest (and so
its key and manifest hash) untouched, by

    python -m acoid_jax.dataset --uncompress data/cache/normal-2-<hash>
"""

from __future__ import annotations

import json
import zipfile
from collections.abc import Sequence
from pathlib import Path

from acoid_jax import cli, npzmap
from acoid_jax import data as data_lib


def _parser():
    p = cli.parser("python -m acoid_jax.dataset", __doc__.split("\n")[0])
    for split in ("train", "val", "test"):
        p.add_argument(f"--{split}", nargs="+", metavar="LOG", help=f"{split} logs (.mcap)")
    p.add_argument("--name", help="dataset name (default: the scenario or network name)")
    p.add_argument("--json", action="store_true", help="print the manifest as JSON")
    p.add_argument(
        "--uncompress", metavar="DIR", help="rewrite dataset DIR's compressed splits uncompressed"
    )
    return p


def logs_from_args(args) -> dict[str, list[Path]] | None:
    """{split: [log paths]} given on the command line, None when none is given.

    Raises DataError for a missing file and UserError for splits without train.
    """
    given = {s: getattr(args, s) for s in ("train", "val", "test") if getattr(args, s)}
    if not given:
        return None
    if "train" not in given:
        raise cli.UserError("logs given without --train LOG ...")
    out = {}
    for split, paths in given.items():
        out[split] = [Path(p) for p in paths]
        for p in out[split]:
            if not p.is_file():
                raise data_lib.DataError(f"--{split}: no log file {p}")
    seen = [p.resolve() for ps in out.values() for p in ps]
    if len(set(seen)) != len(seen):
        raise cli.UserError("a log is given in more than one split (or twice)")
    return out


def network_name(cfg) -> str:
    """The dataset's default name: the user's network or map file, else the scenario."""
    if cfg.sim.osm:
        from acoid_jax.sim.osm import stem

        return stem(cfg.sim.osm)
    if cfg.sim.net:
        return Path(cfg.sim.net).name.split(".net.xml")[0]
    return cfg.sim.scenario


def build(cfg, logs: dict[str, list[Path]] | None, name: str | None = None, *, log=print):
    """(folder, manifest): the dataset of `logs`, or of cfg's scenario runs when None."""
    if logs is None:
        cli.check_sim(cfg)
        logs = data_lib.ensure_logs(cfg, log=log)
        default = network_name(cfg)
    else:
        default = "logs"
    return data_lib.build(logs, cfg.data, name or default, log=log)


def uncompress(folder, *, log=print) -> list[str]:
    """The splits of dataset `folder` that were compressed, now rewritten uncompressed
    (memory-mappable), byte for byte the same arrays; the manifest is not touched. Each
    is streamed to a temporary file renamed over the old one, so a process that has the
    old file open keeps reading it; DataError for a missing or corrupt split."""
    folder = Path(folder)
    done = []
    for split, name in data_lib.read_manifest(folder).get("splits", {}).items():
        path = folder / name
        try:
            if npzmap.is_stored(path):
                continue
            npzmap.copy_stored(path, path)
        except (OSError, zipfile.BadZipFile, npzmap.NpzError) as err:
            raise data_lib.DataError(f"cannot rewrite dataset split {path}: {err}") from None
        log(f"{split}: {path} rewritten uncompressed ({path.stat().st_size / 1e6:.0f} MB)")
        done.append(split)
    return done


@cli.entry
def main(argv: Sequence[str] | None = None) -> int:
    args, cfg = cli.parse(_parser(), argv)
    if args.uncompress:
        done = uncompress(args.uncompress)
        print(f"dataset: {args.uncompress} ({len(done)} split(s) rewritten)")
        return 0
    logs = logs_from_args(args)
    folder, manifest = build(cfg, logs, args.name, log=print if not args.json else (lambda _: None))
    if args.json:
        print(json.dumps({"folder": str(folder)} | manifest, indent=1))
    else:
        print(f"dataset: {folder}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
