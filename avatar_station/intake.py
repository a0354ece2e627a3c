"""Job intake: everything that crossed the link is validated here before anything trusts it.

A JobRequest arrives on ``mmt/up/jobs/<job_id>``. The key's id must be a canonical UUID; the payload must
decode (``common.codec``: size limit, msgpack, schema version, message type, field types, finite arrays)
into a :class:`~common.messages.JobRequest` whose id matches the key (a task of several steps is checked
there too: ``common.messages.task_problem``); every step's DMP must rebuild (``Dmp.from_arrays``) and roll
out to finite poses; every step's reference pose (the object's, for a single grasp), its DMP's start and goal
and its roll-out must lie in the workspace (:mod:`common.workspace`; reason ``bad_pose``, the field named).
Anything else is *rejected*: recorded with a reason code and a message (the job store keeps a ``rejected``
job when the key carries a usable id, otherwise a row in ``rejections``), and the reason goes back on the
downlink. A rejection never raises out of here.

A valid task of several steps (``place``, ``tower``) is accepted like a single grasp; the pipeline runs
it step by step (``avatar_station.task_deploy``).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from common import keys
from common.dmp import Dmp
from common.messages import JobRequest
from common.station import Refusal, decode_sample
from common.workspace import RECORDING_SLACK, PoseError, check_pose, check_poses

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Accepted:
    job_id: str
    request: JobRequest
    dmp: Dmp


Rejected = Refusal
"""A refused job request: the job id its key names (None if the key does not parse), the reason code and
a message (the station-wide :class:`common.station.Refusal`)."""


def parse_job_request(key: str, payload: bytes, *, max_size: int) -> Accepted | Rejected:
    """Validate one uplink JobRequest sample (never raises): key, decoding and ids as for every link
    message (:func:`common.station.decode_sample`), then the DMP."""
    got = decode_sample(key, payload, JobRequest, max_size=max_size, kind=keys.Kind.JOB_REQUEST)
    if isinstance(got, Refusal):
        return got
    request = got.message
    job_id = request.job_id  # the key's: decode_sample checked that they agree
    dmp: Dmp | None = None
    for i, step in enumerate(request.steps(), start=1):
        several = bool(request.then)
        which = f"step {i}'s DMP" if several else "the DMP"
        try:
            rebuilt = step.dmp.to_dmp()
            _times, poses = rebuilt.rollout()
        except (ValueError, FloatingPointError) as exc:
            return Rejected(job_id, "bad_dmp", f"{which} cannot be used: {exc}")
        if not np.all(np.isfinite(poses)):
            return Rejected(job_id, "bad_dmp", f"{which} rolls out to NaN or infinite poses")
        prefix = f"step {i}'s " if several else ""
        field = f"step {i}'s reference_pose" if several else "object_pose"
        try:
            check_pose(field, step.reference_pose, workspace=True)
            check_pose(f"{prefix}dmp.start", rebuilt.start, workspace=True, slack=RECORDING_SLACK)
            check_pose(f"{prefix}dmp.goal", rebuilt.goal, workspace=True, slack=RECORDING_SLACK)
            check_poses(f"{which}'s roll-out", poses, workspace=True, slack=RECORDING_SLACK)
        except PoseError as exc:
            return Rejected(job_id, "bad_pose", str(exc))
        dmp = rebuilt if dmp is None else dmp
    assert dmp is not None
    return Accepted(job_id, request, dmp)
