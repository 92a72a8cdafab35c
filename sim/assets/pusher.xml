<!-- Velocity-controlled pusher, a target object and a distractor on a textured table, seen from
     straight above (dpn/Pusher-v0).
     Everything moves in the plane on slide/hinge joints, so nothing tips over and no contact with the
     table is simulated: table friction is joint damping plus dry friction (frictionloss) on the
     objects' joints, which makes them stop within ~0.05 s once the pusher leaves them.
     The pusher is overdamped like the reacher's joints: velocity = gear x action / damping =
     0.3 m/s x action within milliseconds, so its displacement over one step is ~0.03 m x action. -->
<mujoco model="dpn_pusher">
  <compiler angle="radian"/>
  <option timestep="0.005" integrator="implicitfast" gravity="0 0 0"/>

  <visual>
    <!-- offwidth/offheight are overwritten with the env's image_size at construction. Coarse meshes
         and no shadows/multisampling: invisible at 64x64, and they halve software render time. -->
    <global offwidth="64" offheight="64"/>
    <quality shadowsize="0" offsamples="0" numslices="16" numstacks="8"/>
    <headlight ambient="0.4 0.4 0.4" diffuse="0.35 0.35 0.35" specular="0 0 0"/>
  </visual>

  <asset>
    <!-- Built-in procedural textures only: a low-contrast checkered table (a background an encoder
         must learn to ignore, like the paper's marble) and a striped distractor. -->
    <texture name="table" type="2d" builtin="checker" width="64" height="64"
             rgb1="0.80 0.76 0.68" rgb2="0.68 0.64 0.57"/>
    <material name="table" texture="table" texrepeat="4 4" specular="0" shininess="0"/>
    <texture name="stripes" type="2d" builtin="checker" width="8" height="8"
             rgb1="0.15 0.35 0.90" rgb2="0.90 0.90 0.95"/>
    <material name="distractor" texture="stripes" texrepeat="2 2" specular="0" shininess="0"/>
  </asset>

  <default>
    <geom density="500" friction="0.3 0.005 0.0001" solref="0.01 1"/>
    <default class="object">
      <joint damping="0.5" frictionloss="0.2"/>
    </default>
  </default>

  <worldbody>
    <light name="top" pos="0 0 1" dir="0 0 -1" directional="true" castshadow="false"
           diffuse="0.3 0.3 0.3" specular="0 0 0"/>
    <!-- Orthographic: fovy is the view height in metres (0.4 m: the whole table). -->
    <camera name="top" pos="0 0 0.5" xyaxes="1 0 0 0 1 0" projection="orthographic" fovy="0.4"/>
    <!-- A plane's third size is its rendering grid spacing: 0.2 draws it as one quad (a 1 cm grid
         made every frame 3.5x slower under Mesa's software rasterizer). -->
    <geom name="table" type="plane" size="0.2 0.2 0.2" material="table" contype="0" conaffinity="0"/>

    <body name="pusher" pos="0 0 0.02">
      <joint name="pusher_x" type="slide" axis="1 0 0" damping="20" range="-0.17 0.17" limited="true"/>
      <joint name="pusher_y" type="slide" axis="0 1 0" damping="20" range="-0.17 0.17" limited="true"/>
      <geom name="pusher" type="sphere" size="0.018" mass="0.1" rgba="0.12 0.72 0.22 1"/>
    </body>

    <!-- The target: a red cylinder. Slides keep it on the table (centre within +-0.165 m). -->
    <body name="target" pos="0 0 0.02" childclass="object">
      <joint name="target_x" type="slide" axis="1 0 0" range="-0.165 0.165" limited="true"/>
      <joint name="target_y" type="slide" axis="0 1 0" range="-0.165 0.165" limited="true"/>
      <joint name="target_rot" type="hinge" axis="0 0 1" damping="0.001" frictionloss="0.001"/>
      <geom name="target" type="cylinder" size="0.026 0.02" rgba="0.90 0.14 0.10 1"/>
    </body>

    <!-- The distractor: a blue-and-white checkered box, which turns when pushed off-centre. -->
    <body name="distractor" pos="0 0 0.02" childclass="object">
      <joint name="distractor_x" type="slide" axis="1 0 0" range="-0.165 0.165" limited="true"/>
      <joint name="distractor_y" type="slide" axis="0 1 0" range="-0.165 0.165" limited="true"/>
      <joint name="distractor_rot" type="hinge" axis="0 0 1" damping="0.001" frictionloss="0.001"/>
      <geom name="distractor" type="box" size="0.022 0.022 0.02" material="distractor"/>
    </body>
  </worldbody>

  <actuator>
    <motor name="pusher_x" joint="pusher_x" gear="6" ctrlrange="-1 1" ctrllimited="true"/>
    <motor name="pusher_y" joint="pusher_y" gear="6" ctrlrange="-1 1" ctrllimited="true"/>
  </actuator>
</mujoco>
