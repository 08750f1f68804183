"""Clinical measurements of a limb mesh: ROI volume, surface area and axial slices.

Everything here works in millimetres on a triangle mesh (any STL/PLY/OBJ).

Modules: :mod:`~limbscan.measure.meshes` (loading, clean-up, boundaries, base cut and
caps), :mod:`~limbscan.measure.frame` (the axial frame),
:mod:`~limbscan.measure.sections` (exact plane sections, clipping and capping),
:mod:`~limbscan.measure.roi` (distal end and ROI cut), :mod:`~limbscan.measure.figures`
(the clinical figures), :mod:`~limbscan.measure.plot` (the figure PNG) and
:mod:`~limbscan.measure.results` (stage measure's documents and exported meshes).

Axial frame
    :func:`~limbscan.measure.frame.limb_frame` returns a 4x4 transform from the mesh's
    coordinates into an *axial frame* whose z axis is the limb axis, pointing from the
    proximal end (the base) toward the distal end; the distal end is the end farthest
    from the base.

    ``"base-normal"`` (default): the mesh is in the marker frame (z up from the
    marker plane), and the axial frame *is* the marker frame (identity transform).
    Heights are heights above the marker plane; x (medio-lateral width) and y
    (antero-posterior width) are the marker frame's x and y.

    ``"principal"``: for meshes without a base (CT, other scanners). z is the
    principal axis of the surface (area-weighted, largest spread); the proximal end is
    the end holding the mesh's open rim if it has one, otherwise the wider end. x and
    y are the second and third principal axes (right-handed), the origin's x, y is the
    surface centroid and z = 0 is the mesh's most proximal vertex, so heights are
    measured from the proximal end.

Heights
    Every ``height_mm`` (slice heights, the cut height, the distal height) is a z
    coordinate in the axial frame. The distal end is at ``distal_height_mm``: where
    the section area, fitted by a quadratic over the sections 0.5 to 3 mm below the
    mesh's highest vertex, extrapolates to zero (exact for spherical and ellipsoidal
    caps; one stray or smoothed tip vertex does not move the ROI and its slices), or
    the highest vertex when that fit is ill-posed
    (:func:`~limbscan.measure.roi.distal_height`). Pass ``frame=`` to use one mesh's
    frame for another (e.g. a registered test mesh measured in its reference's frame)
    so that heights mean the same plane on both.

ROI (``limbscan.inputs.RoiSpec``)
    From the distal end down to a cut plane perpendicular to the axis:
    ``length_mm`` -> cut at ``distal - length_mm``; ``height_mm`` -> cut at that
    height (above the base for ``base-normal``); ``landmark_mm`` -> cut through that
    point (mesh coordinates); none -> cut at the base plane z = 0 (``base-normal``) or
    at the proximal end (``principal``), or the whole mesh if it lies above. The ROI
    part is closed by a planar cap triangulated on the exact section polygon (no new
    vertices), so it is watertight whenever the mesh is closed above the cut.

Figures
    ``volume_ml`` (ROI volume, mL = cm^3), ``surface_area_cm2`` (limb surface inside
    the ROI, *without* the cap), ``roi_length_mm`` (distal end to cut), and
    ``n_slices`` slices at the centres of ``n_slices`` equal intervals of the ROI
    (never at its ends): perimeter of the section contour (sum over its loops), its
    enclosed area, and its extents along x (ML) and y (AP) of the axial frame.

Sections are computed exactly from the triangles crossing the plane, chained through
shared edges (no floating-point vertex merging), so a perimeter is the exact length of
the mesh's section polygon.
"""
