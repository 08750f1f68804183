"""Follow one limb over a series of scans (``limbscan track``).

Modules: :mod:`~limbscan.track.series` (the scans and their dates and metadata),
:mod:`~limbscan.track.align` (alignment on the stable proximal band),
:mod:`~limbscan.track.analysis` (figures on the reference's planes, changes, change
maps), :mod:`~limbscan.track.mdc` (the MDC, the verdicts, sock plies),
:mod:`~limbscan.track.outputs` (the output folder, maps, plots) and
:mod:`~limbscan.track.page` (the HTML page). See docs/track.md.
"""
