<?xml version="1.0"?>
<scene version="3.0.0">
    <sensor type="perspective"/>
    <shape type="ply">
        <string name="filename" value="meshes/nowhere.ply"/>
    </shape>
</scene>
