# Field template: swing bridge of the paper's Figure 1. The camera and CX-1 sit on moving
# pier #2; the stationary target is on reference pier #1 (bedrock), the monitored target on
# the pivot pier. Both targets must be in the same field of view. Edit every value marked EDIT.
name: swing-bridge-pivot-pier            # EDIT
store: /srv/hivbdm/swing-bridge.zarr     # EDIT: local path or s3://bucket/prefix/name (pip install 'hivbdm[s3]'; AWS_* environment)
camera:
  plugin: gige
  device: 192.168.10.20                  # EDIT: camera IP or Aravis device id
  pixel_format: Mono12
  packet_size: 8192                      # needs jumbo frames (MTU 9000) on the NIC; else 1400
  exposure_us: 2000
  gain_db: 0
  width: 2592
  height: 2048
  intrinsics:                            # EDIT: from `calibration/` images (docs/estimation.md)
    fx: 20833.3                          # 100 mm lens, 4.8 um pixels
    fy: 20833.3
    cx: 1296.0
    cy: 1024.0
    dist: [0.0, 0.0, 0.0, 0.0, 0.0]
  intrinsics_sigma: {fx: 20.0, fy: 20.0, cx: 5.0, cy: 5.0}
  burst: {frames: 10, fps: 10}
tilt:
  plugin: cx1
  port: /dev/ttyUSB0                     # EDIT
  baudrate: 115200
  rate_hz: 10
  units: deg
  mounting: [[1, 0, 0], [0, 0, -1], [0, 1, 0]]
  # sigma_deg: 0.001                     # optional: burst-mean error vs attitude change; unset: from the readings' Allan deviation (docs/sensors.md)
lvdt:                                    # optional reference (string pot via a Modbus AI module)
  plugin: lvdt-modbus
  transport: rtu
  port: /dev/ttyUSB1                     # EDIT
  device_id: 1
  function: input
  register: 0
  datatype: uint16
  scale: 0.000762951
  offset: 0.0
  rate_hz: 1
targets:
  moving:     {cols: 5, rows: 4, square_mm: 100.0, roi: [600, 800, 1100, 1250]}      # EDIT rois
  stationary: {cols: 5, rows: 4, square_mm: 100.0, roi: [1500, 800, 2000, 1250]}
reference_capture: 0
schedule:
  every: 10min
  duration: 90d
  process_every: 2h          # serve: catch-up runs (each capture also triggers one)
  debounce: 2s               # serve: capture events this close are one run
  batch_resolve_at: "02:00"  # serve: nightly full re-solve, host-local; null disables
processing: {methods: [graph, tilt, target]}
# the graph holds the camera's yaw about gravity to the reference capture's within 0.01 deg
# (processing.yaw_sigma_deg); on a mount that turns more, loosen it or set null (docs/estimation.md)
# with camera.intrinsics_sigma set the graph holds the intrinsics at that calibration and carries
# its sigmas into the error bars (processing.refine_intrinsics: null; docs/estimation.md)
alerts:                                  # docs/alerts.md; secrets only as ${VAR}, env: or block:
  method: graph                          # the result watched (its current version)
  repeat: 6h                             # re-notify an active alert this often (null: never)
  notify:
    - "json://alerts.example.org/hivbdm/${HIVBDM_HOOK_TOKEN}"   # EDIT: any apprise URL
    - env:HIVBDM_ALERT_URL               # a whole URL from the environment (mailto://, slack://, ...)
  rules:
    - {name: dz-limit, kind: threshold, target: moving, axis: dz, abs_above_mm: 5, consecutive: 3}
    - {name: settlement, kind: threshold, target: moving, axis: level_dy, above_mm: 10}
    - {name: creep, kind: rate, target: moving, axis: level_dy, above_mm_per_day: 1, over: 1d}
    - {name: board-lost, kind: target_lost, target: moving, for: 1h}
    - {name: camera-silent, kind: no_capture, for: 30min}
    - {name: processing, kind: run_failed, repeat: 1d}
# each run appends the new captures (processing.incremental: true, the default), re-solving them
# with the last processing.overlap_captures: 8 solved ones; see docs/campaigns.md
