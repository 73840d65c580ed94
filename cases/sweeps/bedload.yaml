# Bed load against the Shields number: the periodic channel of cases/bedload_channel.yaml, 5 cm long (250 grains
# 2.5-3.5 mm, cases/beds/channel_bed_5cm.csv, poured by cases/bedload_bed.yaml in a 5 cm channel: the commands in
# docs/validation.md), with the mixing-length closure, at five slopes S: theta = S (h_s - y_b) / ((s - 1) D) is
# 0.055, 0.09, 0.17, 0.29 and 0.43 for the steady uniform flow. 4 s of flow each (about 45 min on one core with
# four cases side by side). Then
#   python -m tools.transport_curve out/sweep_bedload/runs/* --last 1.0 -o out/sweep_bedload/transport.png
base: ../bedload_channel.yaml
out: ../../out/sweep_bedload
set: [domain.tank.width=0.05, "fluid.blocks[0].x=[0,0.05]", "solids.cylinders[0].file=beds/channel_bed_5cm.csv",
      time.end=4.0, output.frames.enabled=false, output.checkpoint_every=10, backend.threads=1]
axes:
  slope:                                     # gravity (g S, -g sqrt(1 - S^2)), g = 9.81 m/s^2
    - ["gravity=[0.15696,-9.808744]"]        # S = 0.016
    - ["gravity=[0.25506,-9.806684]"]        # S = 0.026
    - ["gravity=[0.4905,-9.79773]"]          # S = 0.05
    - ["gravity=[0.7848,-9.778558]"]         # S = 0.08
    - ["gravity=[1.1772,-9.739112]"]         # S = 0.12
timeout: 7200
