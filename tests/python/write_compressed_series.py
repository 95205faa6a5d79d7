"""Re-encodes a DICOM series with encoders arthrocut shares no code with, so that its
decoders (dicom-rs) can be checked against them.

usage: write_compressed_series.py SRC_DIR OUT_DIR

Writes OUT_DIR/<name>/ for each variant:
  deflate   Deflated Explicit VR Little Endian (1.2.840.10008.1.2.1.99), by pydicom + zlib
  rle       RLE Lossless (1.2.840.10008.1.2.5), pydicom's own RLE encoder
  j2k       JPEG 2000 Lossless (1.2.840.10008.1.2.4.90), pydicom + pylibjpeg-openjpeg
  jpeg      JPEG Baseline (1.2.840.10008.1.2.4.50): each slice windowed to 8 bits, encoded by
            Pillow (libjpeg) and encapsulated by pydicom; OUT_DIR/jpeg/expected.f32 holds
            Pillow's own decode of the same JPEG bytes (float32, slice after slice, in the
            sorted file-name order), since lossy decoders may differ by ±1.
"""

import io
import sys
from pathlib import Path

import numpy as np
import pydicom
from PIL import Image
from pydicom.encaps import encapsulate
from pydicom.uid import (DeflatedExplicitVRLittleEndian, JPEG2000Lossless, JPEGBaseline8Bit,
                         RLELossless)


def main():
    src, out = Path(sys.argv[1]), Path(sys.argv[2])
    files = sorted(p for p in src.iterdir() if p.is_file())
    for name in ("deflate", "rle", "j2k", "jpeg"):
        (out / name).mkdir(parents=True, exist_ok=True)
    expected = []
    for p in files:
        ds = pydicom.dcmread(p)
        ds.decompress() if ds.file_meta.TransferSyntaxUID.is_compressed else None

        d = pydicom.dcmread(p)
        d.file_meta.TransferSyntaxUID = DeflatedExplicitVRLittleEndian
        d.save_as(out / "deflate" / p.name, enforce_file_format=True)

        d = pydicom.dcmread(p)
        d.compress(RLELossless, encoding_plugin="pydicom")
        d.save_as(out / "rle" / p.name, enforce_file_format=True)

        d = pydicom.dcmread(p)
        d.compress(JPEG2000Lossless, encoding_plugin="pylibjpeg")
        d.save_as(out / "j2k" / p.name, enforce_file_format=True)

        d = pydicom.dcmread(p)
        hu = d.pixel_array.astype(np.float64) * float(d.RescaleSlope) + float(d.RescaleIntercept)
        u8 = np.clip((hu + 1000.0) / 3000.0 * 255.0, 0, 255).round().astype(np.uint8)
        buf = io.BytesIO()
        Image.fromarray(u8, mode="L").save(buf, format="JPEG", quality=90)
        jpeg = buf.getvalue()
        expected.append(np.asarray(Image.open(io.BytesIO(jpeg)), dtype=np.float32))
        d.PixelData = encapsulate([jpeg])
        d["PixelData"].VR = "OB"
        d["PixelData"].is_undefined_length = True
        d.BitsAllocated, d.BitsStored, d.HighBit, d.PixelRepresentation = 8, 8, 7, 0
        d.RescaleSlope, d.RescaleIntercept = 1, 0
        d.PhotometricInterpretation = "MONOCHROME2"
        d.LossyImageCompression = "01"
        d.file_meta.TransferSyntaxUID = JPEGBaseline8Bit
        d.save_as(out / "jpeg" / p.name, enforce_file_format=True)
    np.stack(expected).astype("<f4").tofile(out / "jpeg" / "expected.f32")


if __name__ == "__main__":
    main()
