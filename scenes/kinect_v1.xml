<?xml version="1.0" encoding="utf-8"?>
<!--
  Microsoft Kinect v1 (Kinect for Xbox 360), depth stream 640 x 480.

  Intrinsics: fx = fy = 525 px, principal point at the image centre. 525 px is the
  nominal depth-camera focal length used by the TUM RGB-D benchmark (Sturm et al.,
  IROS 2012, "ROS default" calibration 525.0 / 525.0 / 319.5 / 239.5, with pixel
  centres on integers as in this project).
  Range 0.5 - 4.0 m (Microsoft: 0.8 - 4.0 m in default mode; ~0.5 m is where the
  structured-light pattern still resolves; Khoshelham & Elberink, Sensors 2012).
  Depth unit 1 mm (OpenNI / Kinect SDK millimetre depth maps).

  ahs.imaging.presets reads the <default> parameters below and derives fx, fy, cx, cy
  from the perspective sensor exactly as Mitsuba does:
    fx = fy = width / (2 tan(fov / 2))          (fov_axis = x)
    cx = width  / 2 - principal_point_offset_x * width - 0.5
    cy = height / 2 - principal_point_offset_y * height - 0.5
  (Mitsuba's film centres pixel j at j + 0.5, ahs and OpenCV at j.)
  The to_world rotation (180 degrees about z) makes Mitsuba's camera frame the OpenCV
  frame of the project (x right, y down, z forward). near/far clip are z-planes.
  The aov integrator outputs the ray distance from the near-clip plane:
    z = near_clip + aov_depth * d_z   (d_z = z component of the unit ray direction).
-->
<scene version="3.0.0">
    <default name="sensor_name" value="Microsoft Kinect v1"/>
    <default name="depth_unit_mm" value="1.0"/>
    <default name="depth_min_m" value="0.5"/>
    <default name="depth_max_m" value="4.0"/>
    <default name="noise_model" value="kinect_v1"/>

    <integrator type="aov">
        <string name="aovs" value="dd.y:depth"/>
    </integrator>

    <sensor type="perspective" id="depth_camera">
        <float name="fov" value="62.72660442790012"/>
        <string name="fov_axis" value="x"/>
        <float name="principal_point_offset_x" value="0.0"/>
        <float name="principal_point_offset_y" value="0.0"/>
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
