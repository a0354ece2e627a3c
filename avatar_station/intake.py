"""Job intake: everything that crossed the link is validated here before anything trusts it.

A JobRequest arrives on ``mmt/up/jobs/<job_id>``. The key's id must be a canonical UUID; the payload must
decode (``common.codec``: size limit, msgpack, schema version, message type, field types, finite arrays)
into a :class:`~common.messages.JobRequest` whose id matches the key; its DMP must rebuild
(``Dmp.from_arrays``) and roll out to finite poses; the object's pose, the DMP's start and goal and its
roll-out must lie in the workspace (:mod:`common.workspace`; reason ``bad_pose``, the field named). Anything
else is *rejected*: recorded with a reason
code and a message (the job store keeps a ``rejected`` job when the key carries a usable id, otherwise a
row in ``rejections``), and the reason goes back on the downlink. A rejection never raises out of here.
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
    try:
        dmp = request.dmp.to_dmp()
        _times, poses = dmp.rollout()
    except (ValueError, FloatingPointError) as exc:
        return Rejected(job_id, "bad_dmp", f"the DMP cannot be used: {exc}")
    if not np.all(np.isfinite(poses)):
        return Rejected(job_id, "bad_dmp", "the DMP rolls out to NaN or infinite poses")
    try:
        check_pose("object_pose", request.object_pose, workspace=True)
        check_pose("dmp.start", dmp.start, workspace=True, slack=RECORDING_SLACK)
        check_pose("dmp.goal", dmp.goal, workspace=True, slack=RECORDING_SLACK)
        check_poses("the DMP's roll-out", poses, workspace=True, slack=RECORDING_SLACK)
    except PoseError as exc:
        return Rejected(job_id, "bad_pose", str(exc))
    return Accepted(job_id, request, dmp)
