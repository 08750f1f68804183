"""Stage F smooth's mesh work: clean-up, base removal, surface-preserving smoothing
and capping of the limb (:mod:`limbscan.smooth.mesh`)."""
