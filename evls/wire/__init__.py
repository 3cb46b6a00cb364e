"""Wire codecs: the byte formats EVLS speaks (serial NMEA lines, IMAGENEX 831L packets)."""
