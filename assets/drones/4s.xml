<!-- Geometry of the "4s" racing quadrotor (visual + one collision box). Mass and inertia are NOT taken from
     here: quadrace.world sets them from assets/drones/4s.yaml (the single source of truth). Body FLU. -->
<mujoco model="4s">
  <worldbody>
    <body name="drone">
      <freejoint name="root"/>
      <inertial pos="0 0 0" mass="0.752" diaginertia="0.0025 0.0021 0.0043"/>
      <!-- collision: a box around arms and props; drones collide with gates and ground only (contype/conaffinity) -->
      <geom name="hull" type="box" size="0.12 0.14 0.03" contype="1" conaffinity="0" rgba="0.2 0.2 0.25 0.25" group="3"/>
      <!-- visuals: no contacts -->
      <geom name="arm_a" type="capsule" fromto="0.075 -0.10 0 -0.075 0.10 0" size="0.008" contype="0" conaffinity="0" rgba="0.1 0.1 0.1 1" group="1"/>
      <geom name="arm_b" type="capsule" fromto="0.075 0.10 0 -0.075 -0.10 0" size="0.008" contype="0" conaffinity="0" rgba="0.1 0.1 0.1 1" group="1"/>
      <geom name="prop0" type="cylinder" pos="0.075 -0.10 0.01" size="0.0635 0.002" contype="0" conaffinity="0" rgba="0.9 0.2 0.2 0.5" group="1"/>
      <geom name="prop1" type="cylinder" pos="-0.075 0.10 0.01" size="0.0635 0.002" contype="0" conaffinity="0" rgba="0.3 0.3 0.3 0.5" group="1"/>
      <geom name="prop2" type="cylinder" pos="0.075 0.10 0.01" size="0.0635 0.002" contype="0" conaffinity="0" rgba="0.9 0.2 0.2 0.5" group="1"/>
      <geom name="prop3" type="cylinder" pos="-0.075 -0.10 0.01" size="0.0635 0.002" contype="0" conaffinity="0" rgba="0.3 0.3 0.3 0.5" group="1"/>
    </body>
  </worldbody>
</mujoco>
