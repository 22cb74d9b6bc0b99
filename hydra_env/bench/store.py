"""Per-job result files under ``--out/jobs/`` and the sweep's ``manifest.json``.

Each completed job is one JSON file named by its key (:func:`hydra_env.bench.keys.job_key`),
written atomically (a synced temp file renamed into place, the folder synced: a killed driver
leaves either the whole file or none). A file holds its schema, its key, the identity record, a
sha256 of its body, and the body: every policy's steps (arrays as base64 of their raw bytes, so
they come back bit for bit) and the job's cost. :meth:`JobStore.load` checks all of it; a bad file
is a :class:`BadJobFile` naming the file and the defect, and the driver recomputes the job.
Nothing is ever unpickled.

The out folder is untrusted too. A job file is read only if it is a regular file of at most
:data:`JOB_FILE_MAX_BYTES` (:func:`hydra_env.core.files.read_regular_file`): a FIFO, a device (a
symlink to ``/dev/zero``), a directory or a huge file is a :class:`BadJobFile` (recomputed), never
a hang or an exhausted memory; a directory in a job file's place is moved aside (renamed
``<file>.moved-<pid>-<random>``, never deleted) when the job is saved. A session locks the out
folder by its resolved path (two spellings of one folder, one through a symlink, share one lock),
refuses a ``jobs/`` that is a symlink leading outside the out folder, and deletes only the temp
files the store itself writes (``.<file>.tmp-<pid>-<random>``, :func:`new_sibling`'s names).

A run that is refused changes nothing in ``--out`` (nor creates it): :meth:`JobStore.check_out`
checks the folder read-only before anything is written (the CLI calls it before the engine starts,
the session again under the lock). ``--out`` must be a folder (or missing); ``jobs/`` a folder (or
a symlink to one inside ``--out``); an existing ``manifest.json`` a bench manifest hydra-env wrote
(a regular file of at most :data:`MANIFEST_MAX_BYTES`, read with ``read_regular_file``, of schema
:data:`MANIFEST_SCHEMA`: a directory, a FIFO, a symlink to ``/dev/zero`` or someone else's
``manifest.json`` is one :class:`BadOutFolder` line); the tables and plots a run writes
(:data:`OUT_FILES`) regular files, and only beside such a manifest (a folder that holds a
``report.md`` but no manifest is not a bench folder: its files are not ours to replace).
"""

from __future__ import annotations

import base64
import hashlib
import json
import os
import re
import secrets
import stat
from collections.abc import Iterator, Sequence
from contextlib import ExitStack, contextmanager
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from hydra_env.bench.jobs import EpisodeResult, Job, StepRecord, job_record
from hydra_env.bench.keys import job_identity, job_key, weights_digest
from hydra_env.bench.outcome import JobCost, JobOutcome
from hydra_env.core.files import UnsafeFileError, read_regular_file
from hydra_env.core.manifest import describe_kind
from hydra_env.data.storage.atomic import TMP_TAG, fsync_dir, new_sibling, write_lock, write_synced
from hydra_env.data.storage.errors import DatasetBusyError

__all__ = ["JOB_FILE_MAX_BYTES", "JOB_SCHEMA", "MANIFEST_FILE", "MANIFEST_MAX_BYTES", "MANIFEST_SCHEMA", "OUT_FILES",
           "BadJobFile", "BadOutFolder", "JobEntry", "JobStore", "decode_outcome", "encode_outcome", "write_atomic"]

JOB_SCHEMA = "hydra-env/bench-job/1"
MANIFEST_SCHEMA = "hydra-env/bench-manifest/1"
_DTYPES = {"float32", "int8"}  # what StepRecord arrays are (runner._step_record)
JOB_FILE_MAX_BYTES = 512 * 2**20
"""The largest job file :meth:`JobStore.load` reads (512 MiB; a larger one is a :class:`BadJobFile`,
recomputed). A job's file holds its policies' steps, about 5 KB a step on the latent preset (the boxes
as base64; more with crowded scenes): a 200-frame episode of ten policies is some 10 to 20 MB."""
MANIFEST_FILE = "manifest.json"
MANIFEST_MAX_BYTES = 256 * 2**20
"""The largest ``manifest.json`` :meth:`JobStore.check_out` reads (256 MiB; a manifest lists about 1 KB a job,
and a sweep has at most 100000 jobs)."""
OUT_FILES = ("results.json", "results.csv", "differences.csv", "report.md", "ap_vs_noise.png", "scalability.png",
             "domain_scores.png", "threshold_sweep.png", "bev_examples.png", "comm.csv", "ap_vs_mbit.png", "attack.csv", "recovery.csv",
             "attack_roc.png")
"""The files a bench run writes at the top of ``--out`` besides the manifest
(:func:`hydra_env.bench.report.write_outputs` and its plots): replaced only in a bench folder."""
_KEY_CHARS = 24  # a job file is named by the first 24 hex digits of its key
_TEMP_SUFFIX = re.escape(TMP_TAG) + r"\d+-[0-9a-f]{12}"
_JOB_TEMP = re.compile(r"\.[0-9a-f]{1,64}\.json" + _TEMP_SUFFIX)  # a job file is <hex key prefix>.json
_MANIFEST_TEMP = re.compile(r"\.manifest\.json" + _TEMP_SUFFIX)
"""The names of the temp files :func:`write_atomic` writes for a job file (in ``jobs/``) and the
manifest (in ``--out``), as :func:`new_sibling` names them (``.<file>.tmp-<pid>-<12 hex>``): the only
files a session's cleanup deletes."""


class BadJobFile(ValueError):
    """A job file that is missing parts, truncated, of another job or altered (the message says which)."""


class BadOutFolder(RuntimeError):
    """An ``--out`` a bench run must not write into (one line naming the entry and the rule; nothing changed)."""

    def __init__(self, path: Path, problem: str) -> None:
        super().__init__(f"{path} {problem}; refusing to run, nothing in --out was changed (use another --out)")


def write_atomic(path: Path, data: bytes) -> None:
    """``data`` to ``path`` atomically: a synced temp file beside it (:mod:`hydra_env.data.storage.atomic`)
    renamed over ``path``, then the folder synced."""
    tmp = new_sibling(path, TMP_TAG, create=False)
    try:
        write_synced(tmp, data)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    fsync_dir(path.parent)


def _digest(body: Any) -> str:
    return hashlib.sha256(json.dumps(body, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def _array(a: np.ndarray) -> dict[str, Any]:
    a = np.ascontiguousarray(a)
    return {"dtype": a.dtype.name, "shape": list(a.shape), "data": base64.b64encode(a.tobytes()).decode("ascii")}


def _from_array(d: dict[str, Any]) -> np.ndarray:
    if d["dtype"] not in _DTYPES:
        raise BadJobFile(f"array dtype {d['dtype']!r} is not one of {sorted(_DTYPES)}")
    a = np.frombuffer(base64.b64decode(d["data"], validate=True), dtype=d["dtype"])
    return a.reshape([int(n) for n in d["shape"]]).copy()


def _step(s: StepRecord) -> dict[str, Any]:
    """A step as job-file data (``mbit`` only under links, so link-less job files are as before)."""
    return {"final": [_array(a) for a in s.final], "gt": [_array(a) for a in s.gt], "step_ms": s.step_ms,
            "collaborators": s.collaborators, "routes": s.routes, "kinds": s.kinds,
            "domain_scores": s.domain_scores, "iterations": s.iterations, "reward": s.reward,
            **({} if s.mbit is None else {"mbit": s.mbit}),
            **({"attacks": s.attacks} if s.attacks else {}), **({"suspicion": s.suspicion} if s.suspicion else {})}


def _from_step(d: dict[str, Any]) -> StepRecord:
    boxes, scores, labels = (_from_array(a) for a in d["final"])
    gt_boxes, gt_labels = (_from_array(a) for a in d["gt"])
    return StepRecord(final=(boxes, scores, labels), gt=(gt_boxes, gt_labels), step_ms=float(d["step_ms"]),
                      collaborators=int(d["collaborators"]), routes=dict(d["routes"]), kinds=dict(d["kinds"]),
                      domain_scores={k: float(v) for k, v in d["domain_scores"].items()},
                      iterations={k: int(v) for k, v in d["iterations"].items()}, reward=float(d["reward"]),
                      mbit=_finite_or_none(d.get("mbit"), "mbit"),
                      attacks={str(k): str(v) for k, v in dict(d.get("attacks", {})).items()},
                      suspicion={str(k): float(v) for k, v in dict(d.get("suspicion", {})).items()})


def _finite_or_none(value: Any, name: str) -> float | None:
    """``value`` as a float if it is a finite number (not a bool), None if absent; ``ValueError`` else."""
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not np.isfinite(value):
        raise ValueError(f"step {name} must be a finite number; got {value!r:.40}")
    return float(value)


def _cost(d: dict[str, Any]) -> JobCost:
    """A job's cost from its file: the numbers finite numbers (not bools), the host a string, the pid an int."""
    cost = JobCost(**d)
    numbers = {name: getattr(cost, name) for name in ("cpu_s", "peak_rss_mb", "wall_s")}
    for name, value in numbers.items():
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not np.isfinite(value):
            raise ValueError(f"cost {name} must be a finite number; got {value!r:.40}")
    if not isinstance(cost.host, str) or isinstance(cost.pid, bool) or not isinstance(cost.pid, int):
        raise ValueError(f"cost host must be a string and pid an int; got {cost.host!r:.40}, {cost.pid!r:.40}")
    return replace(cost, **{name: float(value) for name, value in numbers.items()})


def encode_outcome(job: Job, outcome: JobOutcome) -> bytes:
    """The file of ``job``'s ``outcome``: schema, key, identity, checksum and body."""
    body = {"episodes": [{"policy": e.policy, "wall_s": e.wall_s, "steps": [_step(s) for s in e.steps]}
                         for e in outcome.episodes],
            "cost": asdict(outcome.cost)}
    payload = {"schema": JOB_SCHEMA, "key": job_key(job), "identity": job_identity(job), "sha256": _digest(body),
               "body": body}
    return json.dumps(payload, separators=(",", ":")).encode()


def decode_outcome(data: bytes, job: Job, index: int) -> JobOutcome:
    """``job``'s outcome from a file's bytes (episodes re-attached to ``job``); :class:`BadJobFile`
    if it is not valid JSON (truncated), of another schema or job, or its body fails the checksum."""
    try:
        payload = json.loads(data)
    except json.JSONDecodeError as exc:
        raise BadJobFile(f"not valid JSON, truncated or corrupt ({exc.msg} at byte {exc.pos})") from None
    except UnicodeDecodeError as exc:
        raise BadJobFile(f"not valid JSON, truncated or corrupt (not {exc.encoding} text at byte {exc.start})") from None
    except RecursionError:
        raise BadJobFile("JSON nested too deeply (not a job file hydra-env writes)") from None
    if not isinstance(payload, dict) or payload.get("schema") != JOB_SCHEMA:
        raise BadJobFile(f"schema is not {JOB_SCHEMA!r}")
    if payload.get("key") != job_key(job):
        raise BadJobFile("it holds another job (key mismatch)")
    body = payload.get("body")
    if not isinstance(body, dict) or payload.get("sha256") != _digest(body):
        raise BadJobFile("checksum mismatch: the body was altered")
    try:
        episodes = [EpisodeResult(job, str(e["policy"]), [_from_step(s) for s in e["steps"]], float(e["wall_s"]))
                    for e in body["episodes"]]
        cost = _cost(body["cost"])
    except (KeyError, TypeError, ValueError, AttributeError, OverflowError, RecursionError) as exc:
        raise BadJobFile(f"malformed body ({type(exc).__name__}: {exc})") from None
    if [e.policy for e in episodes] != [p.name for p in job.policies]:
        raise BadJobFile("its episodes are not the job's policies")
    return JobOutcome(index, episodes, cost)


@dataclass(frozen=True)
class JobEntry:
    """One job of the manifest: its position in the sweep, key and file (relative to the out folder)."""

    index: int
    key: str
    file: str


class JobStore:
    """The job files and manifest of one sweep in ``root`` (the bench's ``--out``)."""

    def __init__(self, root: Path) -> None:
        self.root = Path(root)
        self.jobs_dir = self.root / "jobs"

    def path(self, job: Job) -> Path:
        return self.jobs_dir / f"{job_key(job)[:_KEY_CHARS]}.json"

    @contextmanager
    def session(self) -> Iterator[JobStore]:
        """Hold the out folder's write lock for a sweep (a second driver on the same ``--out``, however
        spelled, fails at once: the lock is taken on the resolved path), after :meth:`check_out` (before
        anything is written, and again under the lock); then make ``--out`` and ``jobs/`` and clear the
        temp files a killed driver left."""
        self.check_out()
        resolved = self.root.resolve()
        resolved.parent.mkdir(parents=True, exist_ok=True)  # for the lock beside --out
        with ExitStack() as stack:
            try:
                stack.enter_context(write_lock(resolved))
            except DatasetBusyError as exc:
                raise RuntimeError(f"another bench is writing {self.root}: {exc}; use another --out") from None
            self.check_out()
            self.root.mkdir(exist_ok=True)
            self.jobs_dir.mkdir(exist_ok=True)
            self._clear_own_temp_files()
            yield self

    def check_out(self) -> None:
        """Check, reading only, that a run may write into ``--out`` (module docstring): :class:`BadOutFolder`
        naming the first entry that is not a folder, not ours or not a regular file, else nothing."""
        if not os.path.lexists(self.root):
            return
        if not self.root.is_dir():
            kind = "a symlink to nothing" if not self.root.exists() else describe_kind(self.root.stat().st_mode)
            raise BadOutFolder(self.root, f"is {kind}, not a folder")
        self._check_jobs_dir()
        has_manifest = self._check_manifest()
        for name in OUT_FILES:
            path = self.root / name
            if not os.path.lexists(path):
                continue
            mode = path.lstat().st_mode
            if not stat.S_ISREG(mode):
                raise BadOutFolder(path, f"is {describe_kind(mode)}: a bench run writes {name} as a regular file")
            if not has_manifest:
                raise BadOutFolder(path, f"is in a folder with no {MANIFEST_FILE} (not a bench out folder hydra-env "
                                         "wrote): it is not ours to replace")

    def _check_jobs_dir(self) -> None:
        """:class:`BadOutFolder` if ``jobs/`` is not a folder, or a symlink that leads outside the out
        folder (or to nothing)."""
        if not os.path.lexists(self.jobs_dir):
            return
        if self.jobs_dir.is_symlink():
            target, root = self.jobs_dir.resolve(), self.root.resolve()
            if target != root and root not in target.parents:
                raise BadOutFolder(self.jobs_dir, f"is a symlink to {target}, outside the out folder {root}: refusing "
                                                  "to write job files there (remove the link)")
        if not self.jobs_dir.is_dir():
            kind = "a symlink to nothing" if not self.jobs_dir.exists() else describe_kind(self.jobs_dir.stat().st_mode)
            raise BadOutFolder(self.jobs_dir, f"is {kind}, not the folder of job files")

    def _check_manifest(self) -> bool:
        """Whether ``--out`` holds a ``manifest.json``; :class:`BadOutFolder` if it is not a bench manifest
        hydra-env wrote (not a regular file, over :data:`MANIFEST_MAX_BYTES`, not JSON, another schema)."""
        path = self.root / MANIFEST_FILE
        if not os.path.lexists(path):
            return False
        mode = path.lstat().st_mode
        if not stat.S_ISREG(mode):
            raise BadOutFolder(path, f"is {describe_kind(mode)}, not the regular file a bench manifest is")
        try:
            payload = json.loads(read_regular_file(path, "bench manifest", MANIFEST_MAX_BYTES,
                                                   "a bench manifest (store.MANIFEST_MAX_BYTES)"))
        except UnsafeFileError as exc:
            raise BadOutFolder(path, exc.problem) from None
        except (UnicodeDecodeError, json.JSONDecodeError, RecursionError) as exc:
            raise BadOutFolder(path, f"is not valid JSON ({type(exc).__name__}), so not a bench manifest hydra-env "
                                     "wrote: it is not ours to replace") from None
        except OSError as exc:
            raise BadOutFolder(path, f"cannot be read ({exc.strerror or exc})") from None
        if not isinstance(payload, dict) or payload.get("schema") != MANIFEST_SCHEMA:
            raise BadOutFolder(path, f"is not a bench manifest hydra-env wrote (schema is not {MANIFEST_SCHEMA!r}): "
                                     "it is not ours to replace")
        return True

    def _clear_own_temp_files(self) -> None:
        """Delete the temp files of job files and the manifest that a killed driver left (regular
        files named as :func:`write_atomic` names them; nothing else, e.g. a user's ``.notes.tmp-1``)."""
        for folder, pattern in ((self.jobs_dir, _JOB_TEMP), (self.root, _MANIFEST_TEMP)):
            for tmp in folder.iterdir():
                if pattern.fullmatch(tmp.name) and stat.S_ISREG(tmp.lstat().st_mode):
                    tmp.unlink(missing_ok=True)

    def write_manifest(self, jobs: Sequence[Job], command: str, engine: str) -> list[JobEntry]:
        """``manifest.json``: the sweep's command, engine and every job with its key and file."""
        from hydra_env.core.version import __version__

        entries = [JobEntry(i, job_key(j), str(self.path(j).relative_to(self.root))) for i, j in enumerate(jobs)]
        payload = {"schema": MANIFEST_SCHEMA, "command": command, "engine": engine, "package": __version__,
                   "weights": weights_digest(), "jobs": [{**asdict(e), "job": job_record(j)} for e, j in
                                                         zip(entries, jobs)]}
        write_atomic(self.root / MANIFEST_FILE, json.dumps(payload, indent=1, default=repr).encode())
        return entries

    def save(self, job: Job, outcome: JobOutcome) -> Path:
        """Write ``job``'s outcome (atomically) and return its path; a directory in its place is
        renamed aside first (``<file>.moved-<pid>-<random>``: a rename cannot replace a directory)."""
        path = self.path(job)
        if path.is_dir() and not path.is_symlink():
            os.rename(path, path.with_name(f"{path.name}.moved-{os.getpid()}-{secrets.token_hex(6)}"))
        write_atomic(path, encode_outcome(job, outcome))
        return path

    def load(self, job: Job, index: int) -> JobOutcome | None:
        """``job``'s stored outcome, None if it has no file; :class:`BadJobFile` (naming the file) if bad,
        including a file that is not a regular file (a directory, FIFO or device) or is over
        :data:`JOB_FILE_MAX_BYTES`, refused unread."""
        path = self.path(job)
        try:
            data = read_regular_file(path, "job file", JOB_FILE_MAX_BYTES, "a job file (store.JOB_FILE_MAX_BYTES)")
        except FileNotFoundError:
            return None
        except UnsafeFileError as exc:
            moved = " (moved aside when the job is saved)" if path.is_dir() and not path.is_symlink() else ""
            raise BadJobFile(f"{path}: {exc.what} {exc.problem}{moved}") from None
        try:
            return decode_outcome(data, job, index)
        except BadJobFile as exc:
            raise BadJobFile(f"{path}: {exc}") from None
