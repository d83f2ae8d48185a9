<?xml version="1.0" encoding="utf-8"?>
<!--
  Intel RealSense SR300 / SR305 (coded light), depth stream 640 x 480.

  Intrinsics: fx = fy = 476.007 px, cx = 313.683, cy = 242.755: the calibration shipped
  with the real SR305 sequence in shared/data/real (its intrinsics.json; that file's
  convention is taken as-is). Horizontal field of view 2 atan(320 / 476.007) = 67.8 deg,
  matching Intel's 68 x 54 deg (librealsense doc/camera_specs.md, SR300 column).
  Range 0.2 - 1.5 m (same source: "Indoor Range 0.2m - 1.5m").
  Depth unit 0.125 mm (1/8 mm; Zabatani et al., "Intel RealSense SR300 Coded Light
  Depth Camera", IEEE TPAMI 42(10), 2020: "0.125mm depth resolution").

  See kinect_v1.xml for how ahs.imaging.presets derives the intrinsics and how the aov
  depth converts to z-depth.
-->
<scene version="3.0.0">
    <default name="sensor_name" value="Intel RealSense SR300/SR305"/>
    <default name="depth_unit_mm" value="0.125"/>
    <default name="depth_min_m" value="0.2"/>
    <default name="depth_max_m" value="1.5"/>
    <default name="noise_model" value="sr300"/>

    <integrator type="aov">
        <string name="aovs" value="dd.y:depth"/>
    </integrator>

    <sensor type="perspective" id="depth_camera">
        <float name="fov" value="67.82264682601415"/>
        <string name="fov_axis" value="x"/>
        <float name="principal_point_offset_x" value="0.0090890625"/>
        <float name="principal_point_offset_y" value="-0.00678125"/>
        <float name="near_clip" value="$depth_min_m"/>
        <float name="far_clip" value="$depth_max_m"/>
        <transform name="to_world">
            <scale x="-1" y="-1" z="1"/>
        </transform>
        <sampler type="stratified">
            <integer name="sample_count" value="1"/>
            <boolean name="jitter" value="false"/>
        </sampler>
        <film type="hdrfilm">
            <integer name="width" value="640"/>
            <integer name="height" value="480"/>
            <rfilter type="box"/>
            <string name="pixel_format" value="luminance"/>
        </film>
    </sensor>
</scene>
