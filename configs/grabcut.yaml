# Segment without the ONNX weights (e.g. before scripts/fetch_models.sh has run):
# GrabCut seeded from the marker prior alone. Masks are looser (mean IoU 0.979-0.984
# against 0.991-0.992 with the ONNX model on the synthetic phantoms).
masks:
  backend: grabcut
