<?xml version="1.0" encoding="UTF-8" ?>
<!--
  rpp_control's Fast DDS profile (ROS 2 Jazzy: Fast DDS 2.14, rmw_fastrtps_cpp).

  The project's processes load it through FASTRTPS_DEFAULT_PROFILES_FILE unless that
  variable is already set (rpp_msgs_py.dds). rmw_fastrtps still sets every ROS QoS
  (reliability, durability, history, depth, ...) from the ROS side; this file changes
  one writer timing only.

  nackSupressionDuration: after a reliable writer sends a sample it ignores negative
  acknowledgements of that sample for this long (the sample is still on its way).
  Fast DDS's default, 0, arms a timer per sample and per reliable reader that fires at
  once: a wake-up of the writer process's event thread, which then takes the writer's
  lock, for every sample. At 1 kHz with the recorder reading every stream that is ~5
  wake-ups per lockstep step. With 5 ms the timer is re-armed at most 200 times a
  second per reader. Repairs of lost samples still follow Fast DDS's heartbeats
  (they come every 3 s by default); only NACKs younger than 5 ms are ignored.
-->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <data_writer profile_name="rpp_control_writer" is_default_profile="true">
    <times>
      <nackSupressionDuration>
        <sec>0</sec>
        <nanosec>5000000</nanosec>
      </nackSupressionDuration>
    </times>
  </data_writer>
</profiles>
