"""Sets one attribute (by keyword) to a value in every DICOM file of a folder, with pydicom:
how tests/adversarial.rs writes implausible values an independent writer could produce."""
import pathlib
import sys

import pydicom

folder, keyword, value = sys.argv[1], sys.argv[2], sys.argv[3]
for p in sorted(pathlib.Path(folder).iterdir()):
    ds = pydicom.dcmread(p)
    setattr(ds, keyword, value)
    ds.save_as(p)
print("ok")
