"""docs/wire.md's worked example is what the codec reads: its bytes decode to the job the page describes,
with demo_amplitude computed as goal - start and a reach that ends at the goal."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from common import codec, keys
from common.messages import JobRequest

DOC = Path(__file__).resolve().parent.parent / "docs" / "wire.md"


def _example_bytes() -> bytes:
    text = DOC.read_text()
    block = text.split("<!-- worked-example:begin -->", 1)[1].split("<!-- worked-example:end -->", 1)[0]
    hexes = [h for line in block.splitlines() if re.match(r"^[0-9a-f]{4}  ", line) for h in line.split()[1:]]
    return bytes(int(h, 16) for h in hexes)


def test_the_worked_example_decodes_to_the_job_the_page_describes() -> None:
    data = _example_bytes()
    assert len(data) == 474 and "Its 474 bytes" in DOC.read_text()
    job = codec.decode(data, expect=JobRequest)
    assert keys.job_request(job.job_id) == "mmt/up/jobs/0b5e2c1a-6f3d-4a8e-9c47-2d1f0e8b7a65"
    assert (job.schema_version, job.schema_minor) == (2, 1)
    assert job.dmp.weights.shape == (6, 2) and not job.dmp.weights.any()
    assert np.array_equal(job.dmp.start, [-0.25, -0.15, 0.30, 0, 0, 0])
    assert np.allclose(job.dmp.demo_amplitude, [0.25, 0.15, -0.278, 0, 0, 0])
    assert job.object_kind == "box" and job.task_kind == "grasp" and job.created_at == 1.8e9
    end = job.dmp.to_dmp().rollout()[1][-1]
    assert np.allclose(end[:3], job.dmp.goal[:3], atol=5e-3)  # zero weights: a reach that ends at the goal
