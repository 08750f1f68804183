# Densify with OpenMVS (InterfaceCOLMAP, DensifyPointCloud with the masks, ReconstructMesh)
# instead of the built-in backend. Needs the OpenMVS 2.3 binaries on PATH or in OPENMVS_BIN.
dense:
  backend: openmvs
