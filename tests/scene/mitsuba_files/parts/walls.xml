<?xml version="1.0"?>
<scene version="3.0.0">
    <!-- floor (faces +y) and back wall (faces +z), both referencing the "white" BSDF -->
    <shape type="rectangle">
        <transform name="to_world">
            <rotate x="1" angle="-90"/>
        </transform>
        <ref id="white"/>
    </shape>
    <shape type="rectangle">
        <transform name="to_world">
            <translate x="0" y="1" z="-1"/>
        </transform>
        <ref name="bsdf" id="white"/>
    </shape>
    <shape type="obj">
        <string name="filename" value="../meshes/tri.obj"/>
        <boolean name="flip_normals" value="true"/>
        <bsdf type="roughconductor"><float name="alpha" value="0.001"/></bsdf>
    </shape>
</scene>
