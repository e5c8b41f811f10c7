"""NeRF in, boxes out: the field, the sampler and the detector as one traced graph.

Above `nerfrpn_jax.nerf` and `nerfrpn_jax.models` (it imports them, and boxes and data;
never detect, which imports it):

* `graph`: field parameters + detector variables + a static `graph.SamplingPlan` ->
  top-k proposals, one pure function, one compiled executable, differentiable in the
  field parameters;
* `resample`: a grid to the detector's voxel scale, and boxes back;
* `saliency`: where a proposal's score is most sensitive to the field's density;
* `edit`: scene editing on a field (density removed inside boxes) and its run folder,
  snapshot and before / after renders.
"""
