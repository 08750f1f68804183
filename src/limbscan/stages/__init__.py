"""Pipeline stages, one module each; the ordered list is limbscan.runner.STAGES."""
