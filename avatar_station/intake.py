"""Job intake: everything that crossed the link is validated here before anything trusts it.

A JobRequest arrives on ``mmt/up/jobs/<job_id>``. The key's id must be a canonical UUID; the payload must
decode (``common.codec``: size limit, msgpack, schema version, message type, field types, finite arrays)
into a :class:`~common.messages.JobRequest` whose id matches the key; its DMP must rebuild
(``Dmp.from_arrays``) and roll out to finite poses. Anything else is *rejected*: recorded with a reason
code and a message (the job store keeps a ``rejected`` job when the key carries a usable id, otherwise a
row in ``rejections``), and the reason goes back on the downlink. A rejection never raises out of here.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from common import codec, keys
from common.dmp import Dmp
from common.messages import JobRequest

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Accepted:
    job_id: str
    request: JobRequest
    dmp: Dmp


@dataclass(frozen=True)
class Rejected:
    job_id: str | None
    reason: str
    message: str


def parse_job_request(key: str, payload: bytes, *, max_size: int) -> Accepted | Rejected:
    """Validate one uplink JobRequest sample (never raises)."""
    try:
        link_key = keys.parse(key)
    except ValueError as exc:
        return Rejected(None, "bad_key", str(exc))
    job_id = link_key.job_id
    if link_key.kind != keys.Kind.JOB_REQUEST or job_id is None:
        return Rejected(None, "bad_key", f"{key!r} is not a job request key")
    try:
        request = codec.decode(payload, expect=JobRequest, max_size=max_size)
    except codec.WireError as exc:
        where = f" ({exc.field})" if exc.field else ""
        return Rejected(job_id, str(exc.reason), f"{exc.message}{where}")
    if request.job_id != job_id:
        return Rejected(job_id, "id_mismatch", f"the message's job_id {request.job_id} is not its key's")
    try:
        dmp = request.dmp.to_dmp()
        _times, poses = dmp.rollout()
    except (ValueError, FloatingPointError) as exc:
        return Rejected(job_id, "bad_dmp", f"the DMP cannot be used: {exc}")
    if not np.all(np.isfinite(poses)):
        return Rejected(job_id, "bad_dmp", "the DMP rolls out to NaN or infinite poses")
    return Accepted(job_id, request, dmp)
