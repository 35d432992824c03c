"""The navigation package: one filter per drone on the models' epoch displacements and the GNSS fixes.

``navigator`` (heading, the epoch's motion, the estimate) -> ``state`` (the filter: propagation, phases,
output) with one module per thing it fuses: ``displacement`` (the displacement model's vector) and
``distance`` (the scalar path) as the propagation, ``gnss`` (the fix: buffered, moved, gated, combined),
``alignment`` (the calibration's closed-form start); ``motion`` the epoch's motion both paths give.
"""
