"""safelane.predictor: k-step state predictors (see docs/predictor.md).

Importing it pins Intel MKL's conditional numerical reproducibility (``MKL_CBWR=AUTO,STRICT``, unless
the environment already sets ``MKL_CBWR``): without it MKL may give results that differ in the last
bits with the memory alignment of its inputs and with its dynamic threading, and a frozen predictor
scored twice on the same windows in two processes has given ADEs that differed in the sixth digit.
MKL reads the variable at its first call, so this works as long as no torch matrix product ran
before the import. It costs nothing measurable (inference of 4,096 windows takes 55 ms either way on
the development machine).
"""

import os

os.environ.setdefault("MKL_CBWR", "AUTO,STRICT")
