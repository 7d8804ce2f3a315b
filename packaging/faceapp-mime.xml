<?xml version="1.0" encoding="UTF-8"?>
<!-- PLY has no MIME type in shared-mime-info; faceapp.desktop refers to this one.
     Install with: xdg-mime install packaging/faceapp-mime.xml -->
<mime-info xmlns="http://www.freedesktop.org/standards/shared-mime-info">
  <mime-type type="model/x-ply">
    <comment>PLY polygon file (Stanford triangle format)</comment>
    <glob pattern="*.ply"/>
    <magic priority="50">
      <match type="string" offset="0" value="ply&#10;"/>
      <match type="string" offset="0" value="ply&#13;&#10;"/>
    </magic>
  </mime-type>
</mime-info>
