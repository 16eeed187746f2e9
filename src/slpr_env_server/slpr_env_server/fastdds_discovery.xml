<?xml version="1.0" encoding="UTF-8" ?>
<!-- The SLPR nodes' Fast DDS profile (slpr_env_server/discovery.py says why):
     10 initial participant announcements 100 ms apart, then one every second instead of every 3 s;
     a participant not heard from for 5 s is gone (20 s by default);
     reliable writers send a heartbeat every 100 ms instead of every 3 s. -->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <participant profile_name="slpr_discovery" is_default_profile="true">
    <rtps>
      <builtin>
        <discovery_config>
          <initialAnnouncements>
            <count>10</count>
            <period><nanosec>100000000</nanosec></period>
          </initialAnnouncements>
          <leaseDuration><sec>5</sec></leaseDuration>
          <leaseAnnouncement><sec>1</sec></leaseAnnouncement>
        </discovery_config>
      </builtin>
    </rtps>
  </participant>
  <data_writer profile_name="slpr_writer" is_default_profile="true">
    <times>
      <heartbeatPeriod><sec>0</sec><nanosec>100000000</nanosec></heartbeatPeriod>
    </times>
  </data_writer>
</profiles>
