<?xml version="1.0" encoding="UTF-8" ?>
<!-- Fast DDS defaults for the stack (launch.sh exports FASTRTPS_DEFAULT_PROFILES_FILE).
     A reliable writer repairs a lost sample only after its next heartbeat; Fast DDS's default
     period (3 s) is longer than a 1000-deep history lasts at 1 kHz, so a sample a starved
     recorder dropped was gone for good. 20 ms repairs it well inside the history. -->
<dds xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <profiles>
    <data_writer profile_name="prosthesis_default_writer" is_default_profile="true">
      <times>
        <heartbeatPeriod>
          <sec>0</sec>
          <nanosec>20000000</nanosec>
        </heartbeatPeriod>
      </times>
    </data_writer>
  </profiles>
</dds>
