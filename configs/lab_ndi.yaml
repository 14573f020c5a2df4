# The paper's robot (configs/paper.yaml) on a real rig tracked by an NDI Aurora through
# scikit-surgerynditracker (docs/lab.md): the 5-DOF sensor on the tip is the first wired
# tool the Aurora reports; a frame whose RMS fit error exceeds 1 mm is refused.
#   softnav track configs/lab_ndi.yaml --lookup LOOKUP --port /dev/ttyACM0 \
#       --tracker ndi:///dev/ttyUSB0 --publish-igtl 18945 -o track.h5
extends: paper.yaml
name: lab_ndi
tracker:
  source: ndi
  ndi_type: aurora
  ndi_tool: 0
  ndi_max_error_mm: 1.0
