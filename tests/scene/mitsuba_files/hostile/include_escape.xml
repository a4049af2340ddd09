<?xml version="1.0"?>
<scene version="3.0.0">
    <include filename="../cornell.xml"/>
</scene>
