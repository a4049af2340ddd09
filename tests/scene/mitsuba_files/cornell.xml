<?xml version="1.0" encoding="utf-8"?>
<!-- A small Cornell-style box exercising defaults, include, ref and every supported BSDF. -->
<scene version="3.0.0">
    <default name="res" value="32"/>
    <default name="ball_r" value="0.3"/>
    <default name="glass" value="bk7"/>

    <integrator type="path">
        <integer name="max_depth" value="8"/>
    </integrator>

    <sensor type="perspective">
        <float name="fov" value="40"/>
        <string name="fov_axis" value="x"/>
        <transform name="to_world">
            <lookat origin="0, 1, 3.5" target="0, 1, 0" up="0, 1, 0"/>
        </transform>
        <sampler type="independent">
            <integer name="sample_count" value="16"/>
        </sampler>
        <film type="hdrfilm">
            <integer name="width" value="$res"/>
            <integer name="height" value="24"/>
            <rfilter type="gaussian"/>
        </film>
    </sensor>

    <bsdf type="twosided" id="white">
        <bsdf type="diffuse">
            <rgb name="reflectance" value="0.7, 0.7, 0.7"/>
        </bsdf>
    </bsdf>

    <include filename="parts/walls.xml"/>

    <shape type="sphere" id="ball">
        <point name="center" x="-0.4" y="$ball_r" z="0"/>
        <float name="radius" value="$ball_r"/>
        <bsdf type="dielectric">
            <string name="int_ior" value="$glass"/>
            <string name="ext_ior" value="air"/>
        </bsdf>
    </shape>

    <shape type="cube">
        <transform name="to_world">
            <scale x="0.2" y="0.4" z="0.2"/>
            <rotate y="1" angle="30"/>
            <translate x="0.4" y="0.4" z="-0.2"/>
        </transform>
        <bsdf type="conductor">
            <string name="material" value="Au"/>
        </bsdf>
    </shape>

    <shape type="rectangle">
        <transform name="to_world">
            <scale x="0.25" y="0.25"/>
            <rotate x="1" angle="90"/>
            <translate x="0" y="1.99" z="0"/>
        </transform>
        <emitter type="area">
            <rgb name="radiance" value="10, 9, 8"/>
        </emitter>
    </shape>
</scene>
