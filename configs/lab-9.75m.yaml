# Lab campaign reproducing the paper's setup (Zhang et al. 2019, section 4.3):
# Genie Nano C2590 (2592x2048, 4.8 um pixels) with a 50 mm lens -> fx = fy = 10416.7 px;
# moving target at 9.75 m, stationary target at 9.85 m, both 5x6-square boards
# (5x4 inner corners) of 31.75 mm squares (~34 px); CX-1 under the camera; LVDT on the camera.
# The device keys point at the emulators started by `make demo` (127.0.0.1).
name: lab-9.75m
store: data/lab-9.75m.zarr
camera:
  plugin: gige
  device: 127.0.0.1
  pixel_format: Mono8              # the C2590 is a colour camera: BayerRG8 with color: bayer_rg
  packet_size: 8192
  exposure_us: 5000
  gain_db: 0
  width: 2592
  height: 2048
  intrinsics: {fx: 10416.7, fy: 10416.7, cx: 1296.0, cy: 1024.0, dist: [-0.05, 0.0, 0.0, 0.0, 0.0]}
  burst: {frames: 10, fps: 10}
tilt:
  plugin: cx1
  port: socket://127.0.0.1:5331
  baudrate: 115200
  rate_hz: 100
  units: deg
  mounting: [[1, 0, 0], [0, 0, -1], [0, 1, 0]]   # sensor x = camera right, sensor y = forward, z = up
lvdt:
  plugin: lvdt-modbus
  transport: tcp
  host: 127.0.0.1
  port: 5502
  device_id: 1
  function: input
  register: 0
  datatype: uint16
  scale: 0.000762951      # 0-65535 over 0-50 mm
  offset: 0.0
  rate_hz: 10
targets:
  moving:     {cols: 5, rows: 4, square_mm: 31.75, roi: [700, 850, 1060, 1230]}
  stationary: {cols: 5, rows: 4, square_mm: 31.75, roi: [1540, 850, 1900, 1230]}
reference_capture: 0
schedule: {every: 10min}
processing:
  keep_versions: 20     # unnamed result versions kept per method; named ones and the current: always
