# The system's reference controller (sbrl.control.reference_controller) through the same app: no
# training, no real data; its metrics are the bar of the comparison (sbrl-table's reference row).
name: reference
