"""Files in and out: DNG/EXIF reading and writing, EXR/PNG/JPEG images."""
