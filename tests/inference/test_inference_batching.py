"""infer.batch_size with the shipped model: triplets batched through the network give the labels of one at a time.

The dense part's convolutions sum in another order in a batch, so the logits move in the last float bits; the
panoptic labels (semantic, instance ids, instance classes) of the test fixture's triplets must not.
"""

from __future__ import annotations

import numpy as np
import pytest

from lptpipe.inference.backend import TripletInput
from lptpipe.inference.model_backend import ModelBackend


@pytest.fixture(scope="module")
def shipped_backend() -> ModelBackend:
    # The range gate as the checkpoint recommends it: the fusion path a default run takes.
    return ModelBackend.from_checkpoint(None, range_gate={"range_gate": 0.5}, fusion={"overlap_thresh": 0.3})


def test_batched_triplets_get_the_labels_they_get_alone(mini_samples, shipped_backend: ModelBackend) -> None:
    items = [
        TripletInput(scene="scene-0103", triplet=t, image=image, pixel_point=np.zeros(1), ground_truth=None)
        for t, (image, _) in enumerate(mini_samples)
    ]
    alone = [shipped_backend.infer([item])[0] for item in items]
    assert sum(p.num_instances for p in alone) > 0  # the comparison below has instances to compare
    for batch_size in (2, len(items)):
        batched = [p for start in range(0, len(items), batch_size)
                   for p in shipped_backend.infer(items[start : start + batch_size])]
        for one, many in zip(alone, batched, strict=True):
            np.testing.assert_array_equal(one.semantic, many.semantic)
            np.testing.assert_array_equal(one.instance, many.instance)
            np.testing.assert_array_equal(one.instance_class, many.instance_class)
            np.testing.assert_allclose(one.instance_score, many.instance_score, rtol=1e-4, atol=1e-5)
