# ROS 2 parameters file for the controller node (ros2 run ... --ros-args --params-file).
# The same file is the default of the NumPy core (delta_control.laws), so there is one
# source of truth. Gains from the paper's Table 2, identical for both laws.
delta_controller:
  ros__parameters:
    law: tdcfos                   # tdcfos | tdcios | tdc
    k_d: [1800.474, 1800.474, 1800.474]   # [paper Table 2]
    k_p: [5.461, 5.461, 5.461]            # [paper Table 2]
    m_bar: [0.001, 0.001, 0.001]          # [paper Table 2], kg*m^2 assumed
    lambda_order: 0.1                     # [paper Table 2, TDCFOS]
    gl_memory: 1000                       # GL short memory N, samples [assumption]
    sampling_period: 0.001                # s [paper section 4]
    tdc_k_p: 900.0                        # eq. 8 proportional gain of the TDC baseline [assumption]
