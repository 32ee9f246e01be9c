<?xml version="1.0"?>
<!-- Lets Drake's PackageMap resolve package://craniodrill/... to this folder. -->
<package format="2">
  <name>craniodrill</name>
  <version>0.1.0</version>
  <description>Models of the craniodrill work cell: the 8-DoF arm (circular rail, linear
    stage, COBOTTA-geometry 6-axis arm) with the micro drill, the clamp with its force
    sensor and specimen mount, and the top microscope camera.</description>
  <maintainer email="craniodrill@localhost">craniodrill developers</maintainer>
  <license>BSD-3-Clause</license>
</package>
