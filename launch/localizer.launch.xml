<?xml version="1.0"?>
<!-- The BiLoc localizer (ros2 launch biloc_ros localizer.launch.xml [cloud_topic:=/points] [model:=FILE] ...).
     Parameters: the package's config/localizer.yaml (every parameter with its default; pass params_file:=YOURS),
     then the arguments below on top. test/test_launch_file.py checks every parameter set here against the
     parameters the running node declares. -->
<launch>
  <arg name="params_file" default="$(find-pkg-share biloc_ros)/config/localizer.yaml"
       description="YAML parameters of biloc_localizer"/>
  <arg name="cloud_topic" default="velodyne_points" description="the LiDAR's sensor_msgs/PointCloud2 topic"/>
  <arg name="model" default="" description="model file (empty: the package's default model)"/>
  <arg name="hypotheses" default="8" description="K diffusion samples per scan (the covariance)"/>
  <arg name="threads" default="1" description="CPU threads of the kernels and torch"/>
  <arg name="global_frame" default="map" description="frame of the published pose"/>
  <arg name="base_frame" default="base_link" description="frame whose pose is published"/>
  <arg name="publish_tf" default="false" description="publish the estimate on /tf (needs tf2_msgs)"/>
  <arg name="use_sim_time" default="false" description="use /clock (bag replay)"/>
  <node pkg="biloc_ros" exec="localizer" name="biloc_localizer" output="screen">
    <param from="$(var params_file)"/>
    <param name="model" value="$(var model)"/>
    <param name="hypotheses" value="$(var hypotheses)"/>
    <param name="threads" value="$(var threads)"/>
    <param name="global_frame" value="$(var global_frame)"/>
    <param name="base_frame" value="$(var base_frame)"/>
    <param name="publish_tf" value="$(var publish_tf)"/>
    <param name="use_sim_time" value="$(var use_sim_time)"/>
    <remap from="velodyne_points" to="$(var cloud_topic)"/>
  </node>
</launch>
