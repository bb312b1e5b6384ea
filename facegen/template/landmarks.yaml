# Readable names for the 68 Multi-PIE landmarks, in the usual 68-point order.
# "right"/"left" are the subject's own. The ICT template reads each point's vertex from the
# kit's FaceXModel/vertex_indices.json (idx_to_landmark_verts); a studio template gives its
# own `name: vertex` mapping instead (see docs/template.md).
version: 1
multipie68:
  # 0-16: jaw contour, from the right ear down to the chin and up to the left ear
  - jaw_right_1
  - jaw_right_2
  - jaw_right_3
  - jaw_right_4
  - jaw_right_5
  - jaw_right_6
  - jaw_right_7
  - jaw_right_8
  - chin
  - jaw_left_8
  - jaw_left_7
  - jaw_left_6
  - jaw_left_5
  - jaw_left_4
  - jaw_left_3
  - jaw_left_2
  - jaw_left_1
  # 17-21: right brow, outer to inner; 22-26: left brow, inner to outer
  - brow_right_outer
  - brow_right_outer_mid
  - brow_right_middle
  - brow_right_inner_mid
  - brow_right_inner
  - brow_left_inner
  - brow_left_inner_mid
  - brow_left_middle
  - brow_left_outer_mid
  - brow_left_outer
  # 27-30: nose bridge, top to tip
  - nose_bridge_top
  - nose_bridge_upper
  - nose_bridge_lower
  - nose_tip
  # 31-35: nose base, right to left
  - nostril_right_outer
  - nostril_right
  - nose_base
  - nostril_left
  - nostril_left_outer
  # 36-41: right eye, clockwise from the outer corner
  - eye_right_outer_corner
  - eye_right_upper_outer
  - eye_right_upper_inner
  - eye_right_inner_corner
  - eye_right_lower_inner
  - eye_right_lower_outer
  # 42-47: left eye, clockwise from the inner corner
  - eye_left_inner_corner
  - eye_left_upper_inner
  - eye_left_upper_outer
  - eye_left_outer_corner
  - eye_left_lower_outer
  - eye_left_lower_inner
  # 48-59: outer lip contour, clockwise from the right corner
  - mouth_corner_right
  - lip_upper_right_outer
  - lip_upper_right_inner
  - lip_upper_middle
  - lip_upper_left_inner
  - lip_upper_left_outer
  - mouth_corner_left
  - lip_lower_left_outer
  - lip_lower_left_inner
  - lip_lower_middle
  - lip_lower_right_inner
  - lip_lower_right_outer
  # 60-67: inner lip contour, clockwise from the right corner
  - inner_mouth_corner_right
  - inner_lip_upper_right
  - inner_lip_upper_middle
  - inner_lip_upper_left
  - inner_mouth_corner_left
  - inner_lip_lower_left
  - inner_lip_lower_middle
  - inner_lip_lower_right
