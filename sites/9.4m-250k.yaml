# A 9.4 m cutterhead (47 disc cutters on 0.1 m tracks) with 250,000 m cutters: the new user's
# machine of issue 14, where `cpu-td3` scored about -840 per episode against the rule's 985.
cutterhead_diameter: 9.4
track_spacing: 0.1
cutter_life: 250000
stroke_length: 1.8
entry_minutes: 25
cutter_change_minutes: 75
