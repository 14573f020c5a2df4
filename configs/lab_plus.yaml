# The paper's robot (configs/paper.yaml) on a real rig whose tracker is streamed by PLUS
# Server over OpenIGTLink (docs/lab.md): the TRANSFORM named TipToTracker is the tip sensor
# in the tracker's frame (PLUS's <Transform From="Tip" To="Tracker"/>).
#   softnav track configs/lab_plus.yaml --lookup LOOKUP --port /dev/ttyACM0 \
#       --tracker igtl://127.0.0.1:18944 --publish-igtl 18945 -o track.h5
extends: paper.yaml
name: lab_plus
tracker:
  source: igtl
  device_name: TipToTracker
