<?xml version="1.0"?>
<!DOCTYPE scene [ <!ENTITY secret SYSTEM "file:///etc/passwd"> ]>
<scene version="3.0.0">
    <shape type="obj"><string name="filename" value="&secret;"/></shape>
</scene>
