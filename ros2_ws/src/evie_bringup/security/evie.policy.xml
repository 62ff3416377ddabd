<?xml version="1.0" encoding="UTF-8"?>
<!-- SROS2 access-control policy of the EVIE stack (docs/security.md says how to use it:
     ros2 security generate_artifacts -k KEYSTORE -p evie.policy.xml). One enclave per
     process the stack starts (its enclave option: /<node>, or /<NS>/<node> under a namespace, with
     ns="/<NS>" in its profiles), names fully qualified. DDS permissions deny what is not
     allowed here, so only /evie_controller may publish /evie/pump_cmd and only /evie_sim
     (the simulator, or the robot's sensor driver in its place) /evie/state.
     tests/test_stack.py checks that every topic and service the running nodes use is
     allowed in their enclave. -->
<policy version="0.2.0">
  <enclaves>
    <!-- the simulator, or on the robot the sensor driver: the only publisher of /evie/state -->
    <enclave path="/evie_sim">
      <profiles>
        <profile ns="/" node="evie_sim">
          <topics publish="ALLOW">
            <topic>/evie/state</topic>
            <topic>/evie/truth</topic>
            <topic>/clock</topic>
            <topic>/diagnostics</topic>
            <topic>/rosout</topic>
            <topic>/parameter_events</topic>
          </topics>
          <topics subscribe="ALLOW">
            <topic>/evie/pump_cmd</topic>
            <topic>/parameter_events</topic>
          </topics>
          <services reply="ALLOW">
            <service>/evie_sim/apply_force</service>
            <service>/evie_sim/start</service>
            <service>/evie_sim/describe_parameters</service>
            <service>/evie_sim/get_parameter_types</service>
            <service>/evie_sim/get_parameters</service>
            <service>/evie_sim/list_parameters</service>
            <service>/evie_sim/set_parameters</service>
            <service>/evie_sim/set_parameters_atomically</service>
            <service>/evie_sim/get_type_description</service>
          </services>
        </profile>
      </profiles>
    </enclave>
    <!-- the observer -->
    <enclave path="/evie_observer">
      <profiles>
        <profile ns="/" node="evie_observer">
          <topics publish="ALLOW">
            <topic>/evie/estimate</topic>
            <topic>/diagnostics</topic>
            <topic>/evie_observer/transition_event</topic>
            <topic>/rosout</topic>
            <topic>/parameter_events</topic>
          </topics>
          <topics subscribe="ALLOW">
            <topic>/evie/state</topic>
            <topic>/evie/pump_cmd</topic>
            <topic>/evie/truth</topic>
            <topic>/clock</topic>
            <topic>/parameter_events</topic>
          </topics>
          <services reply="ALLOW">
            <service>/evie_observer/change_state</service>
            <service>/evie_observer/get_available_states</service>
            <service>/evie_observer/get_available_transitions</service>
            <service>/evie_observer/get_state</service>
            <service>/evie_observer/get_transition_graph</service>
            <service>/evie_observer/describe_parameters</service>
            <service>/evie_observer/get_parameter_types</service>
            <service>/evie_observer/get_parameters</service>
            <service>/evie_observer/list_parameters</service>
            <service>/evie_observer/set_parameters</service>
            <service>/evie_observer/set_parameters_atomically</service>
            <service>/evie_observer/get_type_description</service>
          </services>
        </profile>
      </profiles>
    </enclave>
    <!-- the controller: the only publisher of /evie/pump_cmd -->
    <enclave path="/evie_controller">
      <profiles>
        <profile ns="/" node="evie_controller">
          <topics publish="ALLOW">
            <topic>/evie/pump_cmd</topic>
            <topic>/diagnostics</topic>
            <topic>/evie_controller/transition_event</topic>
            <topic>/rosout</topic>
            <topic>/parameter_events</topic>
          </topics>
          <topics subscribe="ALLOW">
            <topic>/evie/estimate</topic>
            <topic>/clock</topic>
            <topic>/parameter_events</topic>
          </topics>
          <services reply="ALLOW">
            <service>/evie_controller/change_state</service>
            <service>/evie_controller/get_available_states</service>
            <service>/evie_controller/get_available_transitions</service>
            <service>/evie_controller/get_state</service>
            <service>/evie_controller/get_transition_graph</service>
            <service>/evie_controller/describe_parameters</service>
            <service>/evie_controller/get_parameter_types</service>
            <service>/evie_controller/get_parameters</service>
            <service>/evie_controller/list_parameters</service>
            <service>/evie_controller/set_parameters</service>
            <service>/evie_controller/set_parameters_atomically</service>
            <service>/evie_controller/get_type_description</service>
          </services>
        </profile>
      </profiles>
    </enclave>
    <!-- the stack's own process (multi-process runs): its director and its recorder; it
         publishes no loop topic (an excitation run's driver, which does, runs without SROS2
         or with a lab policy of its own) -->
    <enclave path="/evie_stack">
      <profiles>
        <profile ns="/" node="evie_director">
          <topics publish="ALLOW">
            <topic>/rosout</topic>
            <topic>/parameter_events</topic>
          </topics>
          <topics subscribe="ALLOW">
            <topic>/clock</topic>
            <topic>/diagnostics</topic>
            <topic>/parameter_events</topic>
          </topics>
          <services reply="ALLOW">
            <service>/evie_director/describe_parameters</service>
            <service>/evie_director/get_parameter_types</service>
            <service>/evie_director/get_parameters</service>
            <service>/evie_director/list_parameters</service>
            <service>/evie_director/set_parameters</service>
            <service>/evie_director/set_parameters_atomically</service>
            <service>/evie_director/get_type_description</service>
          </services>
          <services request="ALLOW">
            <service>/evie_sim/apply_force</service>
            <service>/evie_sim/start</service>
            <service>/evie_controller/set_parameters</service>
            <service>/evie_observer/change_state</service>
            <service>/evie_observer/get_state</service>
            <service>/evie_controller/change_state</service>
            <service>/evie_controller/get_state</service>
          </services>
        </profile>
        <profile ns="/" node="evie_recorder">
          <topics publish="ALLOW">
            <topic>/diagnostics</topic>
            <topic>/rosout</topic>
            <topic>/parameter_events</topic>
          </topics>
          <topics subscribe="ALLOW">
            <topic>/evie/state</topic>
            <topic>/evie/truth</topic>
            <topic>/evie/estimate</topic>
            <topic>/evie/pump_cmd</topic>
            <topic>/clock</topic>
            <topic>/diagnostics</topic>
            <topic>/parameter_events</topic>
          </topics>
          <services reply="ALLOW">
            <service>/evie_recorder/describe_parameters</service>
            <service>/evie_recorder/get_parameter_types</service>
            <service>/evie_recorder/get_parameters</service>
            <service>/evie_recorder/list_parameters</service>
            <service>/evie_recorder/set_parameters</service>
            <service>/evie_recorder/set_parameters_atomically</service>
            <service>/evie_recorder/get_type_description</service>
          </services>
        </profile>
      </profiles>
    </enclave>
    <!-- the Foxglove bridge a live stack starts: it only listens -->
    <enclave path="/evie_live">
      <profiles>
        <profile ns="/" node="evie_live">
          <topics publish="ALLOW">
            <topic>/rosout</topic>
            <topic>/parameter_events</topic>
          </topics>
          <topics subscribe="ALLOW">
            <topic>/evie/state</topic>
            <topic>/evie/truth</topic>
            <topic>/evie/estimate</topic>
            <topic>/evie/pump_cmd</topic>
            <topic>/clock</topic>
            <topic>/diagnostics</topic>
            <topic>/parameter_events</topic>
          </topics>
          <services reply="ALLOW">
            <service>/evie_live/describe_parameters</service>
            <service>/evie_live/get_parameter_types</service>
            <service>/evie_live/get_parameters</service>
            <service>/evie_live/list_parameters</service>
            <service>/evie_live/set_parameters</service>
            <service>/evie_live/set_parameters_atomically</service>
            <service>/evie_live/get_type_description</service>
          </services>
        </profile>
      </profiles>
    </enclave>
  </enclaves>
</policy>
