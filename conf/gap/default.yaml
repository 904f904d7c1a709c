# Sim-to-real gap diagnosis (napas_gpt.gap). Every key and default lives in the structured
# config napas_gpt.gap.config.GapConfig (stored as gap/base_gap by
# napas_gpt.config.register_all()); this file only extends it. Sections:
#   sim:          the nominal model: fs [Hz] (null, default: follow the log), masses,
#                 gravity, controller (the sim's bandwidth_hz + design rules),
#                 controller_mismatch (use_log, default: the log's own controller --
#                 meta.controller sos/tf/ss coefficients, or its design settings, or
#                 identified from its error -> f_fb -- | error), identify_order (null:
#                 chosen on the log's held-out tail), identify_min_vaf [%], predictor
#                 (exported GP file), pose_lowpass_hz
#   split:        without a held-out log: mode (blocks | tail), block_s, heldout_fraction
#   min_segment_s: valid stretches shorter than this (s) are not used
#   attribution:  noise (bands and Welch segments of the noise floor), significance
#                 (z_critical, min_step_fraction, min_explained, gap_excess_min, max_effects,
#                 min_axis_share, min_step_two_way), bootstrap, local_map (stage 2: loop effects beyond the
#                 learned map's error refitted per log: enabled, axes, knot_spacing_m)
#   localize:     settling_time, display_lowpass_hz, bands, space_bin, pitch_range
#   candidates:   the library; add your own with _target_ (a Candidate subclass):
#                 +gap.candidates.my_effect._target_=mylab.MyCandidate
defaults:
  - base_gap
  - _self_
