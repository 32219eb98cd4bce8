<?xml version="1.0" encoding="UTF-8" ?>
<!-- Fast DDS defaults for the stack (launch.sh exports FASTRTPS_DEFAULT_PROFILES_FILE).
     A reliable writer repairs a lost sample only after its next heartbeat; Fast DDS's default
     period (3 s) is longer than a 1000-deep history lasts at 1 kHz, so a sample a starved
     recorder dropped was gone for good. 20 ms repairs it well inside the history.
     Nack suppression: with Fast DDS's default of 0 every sample sent to every reliable
     reader re-arms a timer that wakes the participant's event thread at once (thread
     wake-ups on the lockstep critical path: 55 000 context switches/s at 1.8 kHz). At 5 ms
     a timer still armed is not re-armed (39 000/s), and a lost sample is still repaired at
     the next heartbeat (a NACK for a sample sent under 5 ms ago waits that long). -->
<dds xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <profiles>
    <data_writer profile_name="prosthesis_default_writer" is_default_profile="true">
      <times>
        <heartbeatPeriod>
          <sec>0</sec>
          <nanosec>20000000</nanosec>
        </heartbeatPeriod>
        <nackSupressionDuration>
          <sec>0</sec>
          <nanosec>5000000</nanosec>
        </nackSupressionDuration>
        <nackSupressionDuration>
          <sec>0</sec>
          <nanosec>5000000</nanosec>
        </nackSupressionDuration>
      </times>
    </data_writer>
  </profiles>
</dds>
