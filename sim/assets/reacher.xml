<!-- Planar 2-link reacher seen from straight above (dpn/Reacher-v0).
     Joints are overdamped (damping 1, gear 4, tiny link inertia), so joint velocity follows the
     torque within a few milliseconds: the displacement between two frames 0.1 s apart is almost
     exactly 0.4 rad x action, i.e. the action is recoverable from the two frames around it.
     Nothing collides (contacts are disabled): the block is a drawing of the target, not an object. -->
<mujoco model="dpn_reacher">
  <compiler angle="radian"/>
  <option timestep="0.01" integrator="implicitfast">
    <flag contact="disable"/>
  </option>

  <visual>
    <!-- offwidth/offheight are overwritten with the env's image_size at construction. Coarse meshes
         and no shadows/multisampling: invisible at 64x64, and they halve software render time. -->
    <global offwidth="64" offheight="64"/>
    <quality shadowsize="0" offsamples="0" numslices="16" numstacks="8"/>
    <headlight ambient="0.35 0.35 0.35" diffuse="0.3 0.3 0.3" specular="0 0 0"/>
  </visual>

  <default>
    <geom contype="0" conaffinity="0" density="1000"/>
    <joint type="hinge" axis="0 0 1" damping="1" limited="false"/>
  </default>

  <worldbody>
    <light name="top" pos="0 0 1" dir="0 0 -1" directional="true" castshadow="false"
           diffuse="0.3 0.3 0.3" specular="0 0 0"/>
    <!-- Orthographic: fovy is the view height in metres, so 0.5 m over image_size pixels frames the
         whole 0.20 m reach plus the fingertip radius with a margin. -->
    <camera name="top" pos="0 0 0.5" xyaxes="1 0 0 0 1 0" projection="orthographic" fovy="0.5"/>
    <geom name="floor" type="plane" size="0.3 0.3 0.3" rgba="0.78 0.78 0.76 1"/>

    <body name="target" mocap="true" pos="0.1 0.1 0.004">
      <geom name="block" type="box" size="0.024 0.024 0.004" rgba="0.92 0.12 0.10 1"/>
    </body>

    <geom name="base" type="cylinder" pos="0 0 0.01" size="0.022 0.01" rgba="0.25 0.25 0.25 1"/>
    <body name="upper_arm" pos="0 0 0.02">
      <joint name="shoulder"/>
      <geom name="upper_link" type="capsule" fromto="0 0 0 0.08 0 0" size="0.018" rgba="0.16 0.36 0.86 1"/>
      <body name="forearm" pos="0.08 0 0.025">
        <joint name="elbow"/>
        <geom name="forearm_link" type="capsule" fromto="0 0 0 0.12 0 0" size="0.02" rgba="0.58 0.22 0.78 1"/>
        <body name="fingertip" pos="0.12 0 0.025">
          <geom name="fingertip" type="sphere" size="0.022" rgba="0.12 0.78 0.22 1"/>
          <site name="fingertip" size="0.005"/>
        </body>
      </body>
    </body>
  </worldbody>

  <actuator>
    <motor name="shoulder" joint="shoulder" gear="4" ctrlrange="-1 1" ctrllimited="true"/>
    <motor name="elbow" joint="elbow" gear="4" ctrlrange="-1 1" ctrllimited="true"/>
  </actuator>
</mujoco>
