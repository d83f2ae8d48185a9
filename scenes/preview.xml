<?xml version="1.0" encoding="utf-8"?>
<!--
  Shaded preview of a hand mesh for reports (ahs.report.mesh_render).

  Everything except the mesh lives here; the mesh is built in Python (mi.Mesh) and
  gets the BSDF "hand_material" below.  ahs.report.mesh_render frames the mesh by
  passing the camera pose, clip planes and key-light direction as parameters:
    origin, target, up    camera look-at ("x, y, z", metres; up is image-up),
    near_clip, far_clip   metres, bracketing the mesh's bounding sphere,
    key_direction         direction the key light travels (world frame),
    width, height, spp    film size (px) and samples per pixel.
  The defaults below view a hand 0.5 m in front of the project's camera frame
  (OpenCV: x right, y down, z forward), as a depth sensor would.

  Lighting: a directional key light from the camera's upper left plus a dim
  constant emitter as fill (it also lights the side away from the key).  The path
  integrator hides directly visible emitters, so background pixels have alpha 0 and
  Python composites them onto the report background.  The film is linear RGBA;
  Python applies the sRGB transfer function when writing the PNG.

  The material (diffuse, two-sided) reads the per-vertex colour attribute
  "vertex_color" (linear RGB); Python fills it with one skin tone when no colours
  are given.
-->
<scene version="3.0.0">
    <default name="width" value="480"/>
    <default name="height" value="360"/>
    <default name="spp" value="16"/>
    <default name="fov" value="30"/>
    <default name="origin" value="0, 0, 0"/>
    <default name="target" value="0, 0, 0.5"/>
    <default name="up" value="0, -1, 0"/>
    <default name="near_clip" value="0.2"/>
    <default name="far_clip" value="1.0"/>
    <default name="key_direction" value="0.45, 0.6, 0.66"/>
    <default name="key_irradiance" value="3.2"/>
    <default name="fill_radiance" value="0.25"/>

    <integrator type="path">
        <!-- Direct light only (max_depth 2: camera ray + one light path vertex): the
             fill light's occlusion already shades between the fingers, and further
             bounces would only add noise to a preview. -->
        <integer name="max_depth" value="2"/>
        <boolean name="hide_emitters" value="true"/>
    </integrator>

    <sensor type="perspective" id="camera">
        <float name="fov" value="$fov"/>
        <string name="fov_axis" value="smaller"/>
        <float name="near_clip" value="$near_clip"/>
        <float name="far_clip" value="$far_clip"/>
        <transform name="to_world">
            <lookat origin="$origin" target="$target" up="$up"/>
        </transform>
        <sampler type="multijitter">
            <integer name="sample_count" value="$spp"/>
        </sampler>
        <film type="hdrfilm">
            <integer name="width" value="$width"/>
            <integer name="height" value="$height"/>
            <string name="pixel_format" value="rgba"/>
            <rfilter type="gaussian"/>
        </film>
    </sensor>

    <emitter type="directional" id="key_light">
        <vector name="direction" value="$key_direction"/>
        <rgb name="irradiance" value="$key_irradiance"/>
    </emitter>

    <emitter type="constant" id="fill_light">
        <rgb name="radiance" value="$fill_radiance"/>
    </emitter>

    <!-- Two-sided, so that a mesh wound the other way round is shaded, not black. -->
    <bsdf type="twosided" id="hand_material">
        <bsdf type="diffuse">
            <texture type="mesh_attribute" name="reflectance">
                <string name="name" value="vertex_color"/>
            </texture>
        </bsdf>
    </bsdf>
</scene>
