<?xml version="1.0" encoding="utf-8"?>
<!--
  Microsoft Kinect v2 (Kinect for Xbox One), time-of-flight depth stream 512 x 424.

  Intrinsics: fx = fy = 365 px, principal point at the image centre (255.5, 211.5). Factory
  calibrations read with libfreenect2 are close to fx = fy = 365.5 px with the principal
  point within a few pixels of the centre (e.g. 365.456 / 254.878 / 205.395); the
  horizontal field of view 2 atan(256 / 365) = 70.1 deg matches Microsoft's 70.6 x 60 deg.
  Range 0.5 - 4.5 m (Microsoft Kinect for Windows v2 specification). Depth unit 1 mm.

  See kinect_v1.xml for how ahs.imaging.presets derives the intrinsics and how the aov
  depth converts to z-depth.
-->
<scene version="3.0.0">
    <default name="sensor_name" value="Microsoft Kinect v2"/>
    <default name="depth_unit_mm" value="1.0"/>
    <default name="depth_min_m" value="0.5"/>
    <default name="depth_max_m" value="4.5"/>
    <default name="noise_model" value="kinect_v2"/>

    <integrator type="aov">
        <string name="aovs" value="dd.y:depth"/>
    </integrator>

    <sensor type="perspective" id="depth_camera">
        <float name="fov" value="70.08932478409066"/>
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
            <integer name="width" value="512"/>
            <integer name="height" value="424"/>
            <rfilter type="box"/>
            <string name="pixel_format" value="luminance"/>
        </film>
    </sensor>
</scene>
